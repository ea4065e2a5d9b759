"""A plan folder: ``motion.csv``, ``plan.json``, ``plan.png``, ``robot.json`` and ``nominal.urdf`` (so that
``poecal simulate --robot DIR --motion DIR/motion.csv`` runs it).
"""

from __future__ import annotations

import json
from pathlib import Path

from .. import files
from ..geometry.robot import Robot
from ..planning.schedule import Plan
from ..walking import motion as motion_mod
from . import results

__all__ = ["MOTION", "PLAN_JSON", "as_written", "write_files"]


MOTION = "motion.csv"


PLAN_JSON = "plan.json"


def as_written(summ: dict) -> dict:
    """A plan's summary as ``plan.json`` holds it: the robot's URDF is the folder's own copy."""
    return {**summ, "robot": {**summ["robot"], "urdf": results.NOMINAL_URDF}}


def write_files(folder: Path, robot: Robot, p: Plan, summ: dict) -> list[str]:
    """Write a plan folder's files into ``folder``: ``motion.csv``, ``plan.json``, ``plan.png``, ``robot.json``
    and ``nominal.urdf`` (so that ``poecal simulate --robot DIR --motion DIR/motion.csv`` runs it); returns
    their names."""
    from . import report as report_mod

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    motion_mod.write_motion(folder / MOTION, p.motion)
    files.write_text(folder / results.NOMINAL_URDF, robot.description.text)
    spec = {**robot.spec.to_json(), "urdf": results.NOMINAL_URDF, "actual_parameters": None}
    files.write_text(folder / "robot.json", json.dumps(spec, indent=1))
    summ = as_written(summ)
    files.write_text(folder / PLAN_JSON, json.dumps(summ, indent=1, default=results.json_default))
    chains = {k: list(c.joint_names) for k, c in robot.model.chains.items()}
    figures = report_mod.plan_figure(folder, p.motion, summ, chains)
    return [MOTION, results.NOMINAL_URDF, "robot.json", PLAN_JSON, *figures]
