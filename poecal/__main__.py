"""``python -m poecal``: the ``poecal`` command (as ``python -m poecal.cli``)."""

import sys

from .cli import main

__all__: list[str] = []

sys.exit(main())
