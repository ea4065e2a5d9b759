"""What the tests share besides fixtures: paths, the walking pipeline on a simulation, the command line."""

from __future__ import annotations

import functools
import importlib
import io
import os
import pkgutil
import shutil
import subprocess
import sys
import tempfile
import traceback
import warnings
from pathlib import Path

import numpy as np

from poecal.estimation import evaluate
from poecal import simulate as S
from poecal.estimation.pipeline import prepare_logs
from poecal.options import PairOptions

REPO = Path(__file__).resolve().parent.parent
DYROS_DIR = REPO / "datasets" / "dyros_jet"
SHARED = REPO.parent / "shared"
#: The compiler of the generated model file (megabytes of straight-line C) where a test builds a program from it:
#: clang when the machine has it (TALOS's 3.3 MB at -O0: 3.2 s against gcc's 9-13 s), else cc. Every generated
#: file is also compiled by gcc, g++ and clang in test_codegen's strict builds.
MODEL_CC = shutil.which("clang") or shutil.which("cc") or shutil.which("gcc")
#: The paper's uniform increment noise (+-0.1 mrad, +-0.2 mm) as per-component std.
PAPER_SIGMA = dict(sigma_rot_rad=1e-4 / np.sqrt(3), sigma_trans_m=2e-4 / np.sqrt(3))


def walk(sim: S.Simulation, **options):
    """The walking pipeline on a simulation's logs (in memory, the same code path as the files)."""
    opts = PairOptions(**{"clock_offset_s": sim.noise.clock_offset_s, **options})
    return prepare_logs(sim.robot, sim.joint_log(), sim.pose_log(), opts)


def observations(sim: S.Simulation, strategy="consecutive", odometry="increment"):
    return walk(sim, strategy=strategy, odometry=odometry).observations


def held_out_errors(robot, params, seed=2, gait=None):
    """Errors of every frame pair within each single-support phase of an independent walk (true angles,
    noise-free camera), against the actual model."""
    return evaluate.walk_errors(S.simulate(robot, gait or S.Gait(), S.Noise(), seed=seed), params)[0]


def run_cli(*args, cwd=None, env=None):
    """``poecal ARGS`` as its own process: the exit code, stdout and stderr as ``subprocess.run`` gives them.
    A forked copy of this test process (its poecal modules loaded once: a fresh interpreter spends 0.3-0.5 s
    importing them for every command), or, with ``env`` (what a module may read when it loads) or where there is
    no fork, ``python -m poecal.cli`` itself."""
    argv = [str(a) for a in args]
    if env is not None or not hasattr(os, "fork"):
        return subprocess.run([sys.executable, "-m", "poecal.cli", *argv], capture_output=True, text=True,
                              cwd=cwd, env=env)
    return forked_cli(argv, cwd)


@functools.cache
def preload_commands() -> None:
    """Import every command's modules (they load lazily, by the command named)."""
    for package in ("poecal.cli", "poecal.jobs"):
        for info in pkgutil.iter_modules(importlib.import_module(package).__path__):
            if info.name != "__main__":
                importlib.import_module(f"{package}.{info.name}")


def forked_cli(argv: list[str], cwd=None) -> subprocess.CompletedProcess:
    """``poecal.cli.main(argv)`` in a child process forked from this one, its file descriptors 1 and 2 (the
    C libraries' output included) captured, Python's default warning filters (not pytest's) and exit codes as
    the interpreter sets them (an uncaught exception: its traceback and 1)."""
    import poecal.cli

    preload_commands()
    with tempfile.TemporaryFile() as out, tempfile.TemporaryFile() as err:
        sys.stdout.flush()
        sys.stderr.flush()
        pid = os.fork()
        if pid == 0:  # the child: never returns into pytest
            code = 1
            try:
                os.dup2(out.fileno(), 1)
                os.dup2(err.fileno(), 2)
                sys.stdout = open(1, "w", encoding="utf-8", closefd=False)
                sys.stderr = open(2, "w", encoding="utf-8", closefd=False)
                sys.stdin = open(os.devnull)
                sys.argv = ["poecal", *argv]
                warnings.resetwarnings()
                for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                    warnings.simplefilter("ignore", category)
                if cwd is not None:
                    os.chdir(cwd)
                try:
                    code = poecal.cli.main(argv)
                except SystemExit as e:
                    code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
                    if isinstance(e.code, str):
                        print(e.code, file=sys.stderr)
                code = code if isinstance(code, int) else 0
            except BaseException:
                traceback.print_exc()
                code = 1
            finally:
                try:
                    sys.stdout.flush()
                    sys.stderr.flush()
                finally:
                    os._exit(code)
        _, status = os.waitpid(pid, 0)
        out.seek(0)
        err.seek(0)
        # text as subprocess.run(text=True) gives it: universal newlines ("\r" and "\r\n" read as "\n")
        text = [io.TextIOWrapper(f, encoding="utf-8", errors="replace", newline=None).read() for f in (out, err)]
        return subprocess.CompletedProcess(["poecal", *argv], os.waitstatus_to_exitcode(status), *text)


def one_line_error(r) -> bool:
    """A failed command that printed exactly one error line and no traceback."""
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln]
    return r.returncode == 2 and "Traceback" not in r.stderr and len(lines) == 1
