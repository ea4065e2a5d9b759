"""The ``poecal plan`` job: a motion the robot executes on its own feet so that its head camera's odometry
determines what walking cannot (:mod:`poecal.planning`), written as a plan folder
(:func:`poecal.outputs.plans.write_files`).
"""

from __future__ import annotations

from typing import Callable

from ..geometry.robot import Robot, RobotSpec
from ..outputs import plans, results
from ..planning.options import PlanOptions
from ..planning.schedule import describe, plan
from ..walking import motion as motion_mod

__all__ = ["run"]


def run(spec: RobotSpec, options: PlanOptions, out, progress: Callable[[str], None] | None = None,
        workers: int | None = None) -> dict:
    """Plan (on ``workers`` processes, :func:`poecal.planning.schedule.plan`), check, predict and write the plan
    folder ``out`` (all or nothing; see :func:`write_files`)."""
    say = progress or (lambda _m: None)
    results.check_destination(out, [spec.urdf], "plan")
    robot = Robot.load(spec)
    say(f"planning {options.duration_s:g} s for {robot.description.name}: {len(robot.joint_names)} joints on the "
        "chains" + ("" if motion_mod.has_inertials(robot.description) else
                    "; the URDF has no inertials: the pelvis stands in for the centre of mass"))
    p = plan(robot, options, say, workers)
    say("predicting the calibration from the plan and from a walk of the same duration")
    summ = plans.as_written(describe(robot, p, options))
    with results.writing(out, "plan", [spec.urdf]) as w:
        for name in plans.write_files(w.folder, robot, p, summ):
            w.path(name)
    return summ
