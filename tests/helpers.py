"""What the tests share besides fixtures: paths, the walking pipeline on a simulation, the command line."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np

from poecal.estimation import evaluate
from poecal import simulate as S
from poecal.estimation.pipeline import prepare_logs
from poecal.options import PairOptions

REPO = Path(__file__).resolve().parent.parent
DYROS_DIR = REPO / "datasets" / "dyros_jet"
SHARED = REPO.parent / "shared"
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
    return subprocess.run([sys.executable, "-m", "poecal.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env)


def one_line_error(r) -> bool:
    """A failed command that printed exactly one error line and no traceback."""
    lines = [ln for ln in r.stderr.splitlines() if "error" in ln]
    return r.returncode == 2 and "Traceback" not in r.stderr and len(lines) == 1
