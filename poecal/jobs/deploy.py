"""The ``poecal codegen`` job: the C sources to deploy a calibration result on the robot.

The calibrated kinematics and residuals always (of the two sole -> camera chains, or of a tracker result's
base -> tool chain); for a walking calibration (a result with its pairs) also the
on-board monitor, whose constants (the calibrated parameters, their covariance, the noise) are those
``poecal monitor`` uses (:func:`poecal.outputs.stored.monitor_of`), so the C and the Python monitor agree.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable

from ..errors import InputError
from ..geometry.robot import Robot
from ..estimation.monitoring import MonitorOptions
from ..outputs import codegen, results
from ..outputs.stored import monitor_of, tracker_models

__all__ = ["generate_for_result", "deflection_of"]


def generate_for_result(result_dir: str | os.PathLike, out: str | os.PathLike, prefix: str = "poecal",
                        monitor: MonitorOptions | None = MonitorOptions(),
                        progress: Callable[[str], None] | None = None) -> list[Path]:
    """:func:`poecal.outputs.codegen.generate` for the calibrated model of a result folder (its calibrated.urdf and the
    robot setup of its run), with the monitor of ``monitor`` options when the result is a walking calibration
    (``None``: no monitor). C code written inside the result folder is recorded there (and replaced with it
    by the next run)."""
    res = results.read(result_dir)
    results.check_destination(out, [res.folder], "c")  # never over the result itself, nor another poecal folder
    bend = deflection_of(res)
    if res.kind == "tracker":  # an arm's chain base -> tool, calibrated against a tracker: no walk to monitor
        written = codegen.generate(tracker_models(res)[1], out, prefix, deflection=bend)
        _register(res, out)
        return written
    robot = Robot.load(res.robot_spec("calibrated"))
    mon = None
    if monitor is not None and res.has("pairs"):
        try:
            mon = monitor_of(res, robot, monitor)
        except InputError as e:  # e.g. a result without its noise settings: the kinematics still deploy
            (progress or (lambda _m: None))(f"no monitor: {e}")
    written = codegen.generate(robot.model, out, prefix, monitor=mon, deflection=bend)
    _register(res, out)
    return written


def deflection_of(res: results.ResultFolder) -> "codegen.Deflection | None":
    """A result's joint compliances as the generated FK applies them (link angle ``q + factor * tau``): a tracker
    calibration's links are ``q + c tau`` with ``tau`` the gravity torque; a walk's are the encoders less
    ``c tau`` with ``tau`` the torque the joint holds (so ``factor = -c``)."""
    comp = (res.summary.get("compliance") or {}).get("values_rad_per_Nm") or {}
    if not comp:
        return None
    if res.kind == "tracker":
        return codegen.Deflection(dict(comp), "the joint's gravity torque (N m, from the URDF's inertials in the "
                                              "posture, as poecal calibrate-tracker computes it)")
    return codegen.Deflection({j: -c for j, c in comp.items()},
                              "the torque the joint holds (N m, on its child's side, as poecal calibrate computes "
                              "it from the floor's wrench under the support sole, or quasi-static)")


def _register(res: results.ResultFolder, out: str | os.PathLike) -> None:
    folder, dest = res.folder.resolve(), Path(out).resolve()
    if folder in dest.parents:
        results.register_derived(folder, [str(dest.relative_to(folder))])
