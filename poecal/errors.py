"""Errors that poecal reports to a user as one line (the command line prints them without a traceback).

A message names the option that fixes it by its library name, marked with :func:`option`; the library renders
the mark as the keyword (``odometry='pose'``), the command line as its flag (``--odometry pose``), so that the
core never quotes command-line flags and both front ends give the same advice.

>>> e = InputError(f"anchored pairs model per-pose noise: set {option('odometry', 'pose')}")
>>> str(e)
"anchored pairs model per-pose noise: set odometry='pose'"
>>> e.render({"odometry": "--odometry"})
'anchored pairs model per-pose noise: set --odometry pose'
"""

from __future__ import annotations

import re
from typing import Mapping

__all__ = ["option", "render", "PoecalError", "InputError", "SolveError", "MisfitError", "PoecalWarning"]

_MARK = re.compile("\u27e8([A-Za-z_][A-Za-z0-9_]*)(?:=([^\u27e9]*))?\u27e9")


def option(name: str, value: object = None) -> str:
    """A reference to the option ``name`` (and a value for it) inside an error or warning message."""
    return f"\u27e8{name}\u27e9" if value is None else f"\u27e8{name}={value}\u27e9"


def render(text: str, flags: Mapping[str, str] | None = None) -> str:
    """``text`` with its option marks written as command-line flags (those in ``flags``) or keywords."""

    def one(m: re.Match) -> str:
        name, value = m.group(1), m.group(2)
        if flags is not None and name in flags:
            return flags[name] if value is None else f"{flags[name]} {value}"
        return name if value is None else f"{name}={value!r}"

    return _MARK.sub(one, text)


class PoecalError(Exception):
    """A problem with the user's input or a failed computation, stated with what to do about it."""

    def __str__(self) -> str:
        return render(super().__str__())

    def render(self, flags: Mapping[str, str] | None = None) -> str:
        return render(str(self.args[0]) if self.args else "", flags)


class InputError(PoecalError, ValueError):
    """Bad input: the message names the file, the field and the fix."""


class SolveError(PoecalError):
    """A calibration that did not produce a trustworthy result."""


class MisfitError(SolveError):
    """The data contradict the model far beyond the stated noise: a wrong input more likely than a bent robot."""


class PoecalWarning(UserWarning):
    """Something a user should know about a result that is still written (the command line prints it)."""
