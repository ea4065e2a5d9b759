"""Errors that poecal reports to a user as one line (the CLI prints them without a traceback)."""


class PoecalError(Exception):
    """A problem with the user's input or a failed computation, stated with what to do about it."""


class InputError(PoecalError, ValueError):
    """Bad input: the message names the file, the field and the fix."""


class SolveError(PoecalError):
    """A calibration that did not produce a trustworthy result."""
