"""poecal: kinematic calibration of humanoid robots from joint encoders and head-camera odometry while walking.

The method: the sole of the support foot is a temporary fixed frame during single support; the chain sole ->
camera is a local product of exponentials whose link twists are identified from relative camera poses.

The package reads like the pipeline: ``geometry`` (lie, chain, urdf, robot) -> ``walking`` (data, rosbag,
support, sync, pairs, motion) -> ``estimation`` (residual, solve, pipeline, calibration, streaming, ...) and
``planning`` (trajectory, postures, constraints, excitation, schedule) -> ``outputs`` (results, tables, report,
codegen) -> ``jobs`` (one per command) -> ``cli``. Each module has one import path
(``from poecal.geometry import urdf``); this package exports the handful of names a user needs:

>>> import poecal
>>> poecal.Settings().solver, poecal.PlanOptions().duration_s
('gn', 60.0)
"""

from __future__ import annotations

import importlib as _importlib
import os as _os
from typing import TYPE_CHECKING

# Small dense matrices (6x42, 42x42): multi-threaded BLAS only adds synchronisation cost on them. Set before
# numpy loads; every entry point (the command line, study workers) imports this package first.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.2.0"

#: The public names and the modules that own them; they load on first use, so that ``import poecal`` (and the
#: command line's start) does not load numpy or CasADi.
_EXPORTS = {
    "Robot": "geometry.robot", "RobotSpec": "geometry.robot",
    "PairOptions": "walking.pairs",
    "Inputs": "estimation.pipeline", "WalkSource": "estimation.pipeline", "prepare": "estimation.pipeline",
    "prepare_logs": "estimation.pipeline",
    "Calibration": "estimation.calibration", "calibrate": "estimation.calibration",
    "Settings": "options", "fit": "estimation.solve",
    "MonitorOptions": "estimation.monitoring",
    "TrackerInputs": "estimation.tracker_fit", "calibrate_tracker": "estimation.tracker_fit",
    "PlanOptions": "planning.options", "plan": "planning.schedule",
    "Gait": "simulate", "Noise": "simulate",
    "PoecalError": "errors", "InputError": "errors", "MisfitError": "errors", "SolveError": "errors",
    "PoecalWarning": "errors",
}
__all__ = sorted(_EXPORTS) + ["__version__"]

if TYPE_CHECKING:  # what the lazy exports are, for type checkers and editors
    from .errors import InputError, MisfitError, PoecalError, PoecalWarning, SolveError
    from .estimation.calibration import Calibration, calibrate
    from .estimation.monitoring import MonitorOptions
    from .estimation.pipeline import Inputs, WalkSource, prepare, prepare_logs
    from .estimation.solve import fit
    from .estimation.tracker_fit import TrackerInputs, calibrate_tracker
    from .geometry.robot import Robot, RobotSpec
    from .planning.options import PlanOptions
    from .planning.schedule import plan
    from .options import Settings
    from .simulate import Gait, Noise
    from .walking.pairs import PairOptions


def __getattr__(name: str):
    if name not in _EXPORTS:
        raise AttributeError(f"module 'poecal' has no attribute {name!r}")
    value = getattr(_importlib.import_module(f"{__name__}.{_EXPORTS[name]}"), name)
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(_EXPORTS))
