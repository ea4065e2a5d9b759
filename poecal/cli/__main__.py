"""``python -m poecal.cli``: the ``poecal`` command."""

import sys

from . import main

__all__: list[str] = []

sys.exit(main())
