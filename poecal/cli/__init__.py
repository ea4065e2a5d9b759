"""poecal's command line: argument parsing only; the work is done by the library.

One module per command (``register`` declares its arguments with the library's defaults, ``run`` calls its job
and prints); :mod:`poecal.cli.common` holds what commands share. Only the chosen command's module is loaded, so
``poecal --help`` starts without the numerical libraries. An error is printed as one line, its option
references rendered as this command line's flags (:data:`poecal.cli.common.FLAGS`); a warning as one
``poecal: warning:`` line.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import sys
import warnings

from .. import __version__
from ..errors import PoecalError, PoecalWarning, render

__all__ = ["COMMANDS", "Parser", "command_module", "build_parser", "STORAGE_ERRORS", "storage_error", "main"]

#: Command -> (its module in this package, its one-line help).
COMMANDS = {
    "chain": ("chain", "show the local-POE chain between two links of a URDF"),
    "demo": ("demo", "the paper's experiment end to end (simulate, calibrate, evaluate, report)"),
    "report": ("report", "(re)generate report.html and the PNG figures of a result folder"),
    "study": ("study", "systematic studies: run a grid of seeded trials, summarize the results"),
    "codegen": ("codegen", "generate C code of a calibration result (forward kinematics, residual, and for a walking "
                           "calibration the on-board monitor)"),
    "calibrate": ("calibrate", "calibrate legs and camera mount from joint and camera logs"),
    "calibrate-tracker": ("tracker", "calibrate a fixed-base chain (an arm; camera -> hand) from a tracker's postures"),
    "validate": ("validate", "predict new data with a result: tracker postures or a new walk"),
    "simulate": ("simulate", "simulate a walk and its joint and camera logs"),
    "monitor": ("monitor", "replay a walk against a result: change detection, re-estimation"),
    "plan": ("plan", "design a calibration motion the robot executes on its own feet"),
}


class _DefaultsShown(argparse.ArgumentDefaultsHelpFormatter):
    """Help that names each option's default, where it has one worth naming (not None, False or empty)."""

    def _get_help_string(self, action):
        if action.default in (None, False, [], (), argparse.SUPPRESS) or "%(default)" in (action.help or ""):
            return action.help
        return super()._get_help_string(action)


class Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``poecal calibrate: error: ...; see poecal calibrate --help``; the help shows
    each option's default."""

    def __init__(self, *args, **kwargs):
        kwargs.setdefault("formatter_class", _DefaultsShown)
        super().__init__(*args, **kwargs)

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def command_module(name: str):
    """The module of command ``name`` (``poecal.cli.calibrate`` for ``calibrate``)."""
    return importlib.import_module(f"{__name__}.{COMMANDS[name][0]}")


def build_parser(commands=None) -> argparse.ArgumentParser:
    """The parser; the arguments of ``commands`` (default: all) declared, the others listed by name and help."""
    p = Parser(prog="poecal", description="Humanoid kinematic calibration from walking logs.")
    p.add_argument("--version", action="version", version=f"poecal {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=Parser)
    for name, (_, help_text) in COMMANDS.items():
        c = sub.add_parser(name, help=help_text)
        if commands is None or name in commands:
            module = command_module(name)
            module.register(c)
            if hasattr(module, "run"):
                c.set_defaults(func=module.run)
    return p


#: What a failed write says, and what to do about it (results are staged: the previous one is left as it was).
STORAGE_ERRORS = {
    errno.ENOSPC: "the disk is full; free space (or write elsewhere) and run again",
    errno.EDQUOT: "the disk quota is used up; free space (or write elsewhere) and run again",
    errno.EROFS: "the file system is read-only; write elsewhere",
    errno.EACCES: "permission denied; write to a folder you can write",
    errno.EPERM: "not permitted; write to a folder you can write",
}


def storage_error(e: OSError) -> str | None:
    """One line for an operating-system error of writing (full disk, read-only folder), None for others."""
    why = STORAGE_ERRORS.get(e.errno)
    if why is None:
        return None
    where = e.filename or "the output"
    return f"{where}: cannot write: {why} (nothing was replaced: a result is written whole or not at all)"


def _show_warning(message, category, filename, lineno, file=None, line=None):
    from .common import FLAGS

    if issubclass(category, PoecalWarning):
        print(f"poecal: warning: {render(str(message), FLAGS)}", file=sys.stderr)
    else:
        print(warnings.formatwarning(message, category, filename, lineno, line), end="", file=sys.stderr)


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if len(argv) == 1 and argv[0] in ("--version", "-V"):
        print(f"poecal {__version__}")  # without building the parser
        return 0
    # the command is the first word (the top level has no options with values): only its module loads
    chosen = [a for a in argv if not a.startswith("-")][:1]
    args = build_parser(chosen).parse_args(argv)
    warnings.showwarning = _show_warning
    try:
        return args.func(args)
    except PoecalError as e:
        from .common import FLAGS

        print(f"poecal: error: {e.render(FLAGS)}", file=sys.stderr)
        return 2
    except OSError as e:
        line = storage_error(e)
        if line is None:
            raise
        print(f"poecal: error: {line}", file=sys.stderr)
        return 2
