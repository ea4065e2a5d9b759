"""poecal: kinematic calibration of humanoid robots from joint encoders and head-camera odometry while walking.

The method: the sole of the support foot is a temporary fixed frame during single support; the chain sole ->
camera is a local product of exponentials whose link twists are identified from relative camera poses.

The package reads like the pipeline: ``geometry`` (lie, chain, urdf, robot) -> ``walking`` (data, rosbag,
support, sync, pairs) -> ``estimation`` (residual, compiled, identify, prior, solve, evaluate) -> ``simulate``
-> ``outputs`` (results, report, codegen) -> ``jobs`` (calibrate, clock, demo, study, ...) -> ``cli``. Every
module is importable from here by its name (``from poecal import urdf, solve``); they load on first use.
"""

import importlib as _importlib
import importlib.abc as _abc
import importlib.util as _util
import os as _os
import sys as _sys

# Small dense matrices (6x42, 42x42): multi-threaded BLAS only adds synchronisation cost on them. Set before
# numpy loads; every entry point (the command line, study workers) imports this package first.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")

__version__ = "0.2.0"

#: Public module name -> the subpackage that holds it.
MODULES = {
    "lie": "geometry", "batch": "geometry", "chain": "geometry", "urdf": "geometry", "robot": "geometry",
    "inertia": "geometry",
    "data": "walking", "rosbag": "walking", "support": "walking", "sync": "walking", "pairs": "walking",
    "motion": "walking", "design": "estimation",
    "residual": "estimation", "compiled": "estimation", "identify": "estimation", "prior": "estimation",
    "problem": "estimation", "tracking": "estimation",
    "solve": "estimation", "evaluate": "estimation", "streaming": "estimation",
    "results": "outputs", "report": "outputs", "codegen": "outputs",
    "calibrate": "jobs", "clock": "jobs", "demo": "jobs", "study": "jobs", "simulation": "jobs", "tracker": "jobs",
    "validate": "jobs", "plan": "jobs", "monitor": "jobs", "deploy": "jobs",
    "simulate": None, "datasets": None, "errors": None, "files": None, "options": None, "linalg": None,
}


def _target(name: str) -> str:
    package = MODULES[name]
    return f"{__name__}.{package}.{name}" if package else f"{__name__}.{name}"


def __getattr__(name: str):
    if name not in MODULES:
        raise AttributeError(f"module 'poecal' has no attribute {name!r}")
    module = _importlib.import_module(_target(name))
    globals()[name] = module
    return module


class _Alias(_abc.MetaPathFinder, _abc.Loader):
    """``import poecal.urdf`` (and ``from poecal.urdf import ...``) give the module ``poecal.geometry.urdf``."""

    def find_spec(self, fullname, path=None, target=None):
        head, _, name = fullname.rpartition(".")
        if head == __name__ and MODULES.get(name):
            return _util.spec_from_loader(fullname, self)
        return None

    def create_module(self, spec):
        return _importlib.import_module(_target(spec.name.rpartition(".")[2]))

    def exec_module(self, module):
        pass


if not any(isinstance(f, _Alias) for f in _sys.meta_path):
    _sys.meta_path.append(_Alias())


def __dir__():
    return sorted(list(globals()) + list(MODULES))
