"""The ``poecal simulate`` job: a walk of an "actual" robot, written in poecal's input formats, with the pair
count the walking pipeline finds in it."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

from .. import datasets
from .. import simulate as sim_mod
from ..errors import InputError, option
from ..geometry.robot import Robot
from ..outputs import results
from ..walking import motion as motion_mod
from ..walking import pairs, rosbag

if TYPE_CHECKING:  # the physics extra is imported only when it runs
    from ..physics.engine import PhysicsOptions

__all__ = ["ACTUAL", "ENGINES", "DEFAULT_SEED", "BagFormat", "SimulationSummary", "changed_parameters", "run"]

#: The actual robot of a simulation: ``auto`` its actual_parameters table if the setup has one (DYROS-JET's
#: Table I), else a seeded random deformation; ``table``; ``random``.
ACTUAL = ("auto", "table", "random")
#: The simulators: poecal's kinematic one (rigid links, a support sole exactly fixed) and MuJoCo's contact
#: physics (the ``[physics]`` extra, :mod:`poecal.physics`).
ENGINES = ("kinematic", "mujoco")
#: The seed of the deformation and the noise when none is given.
DEFAULT_SEED = 1


@dataclass(frozen=True)
class BagFormat:
    """How a simulated walk is also written as a ROS 2 bag (``walk.bag``)."""

    storage: str = "mcap"
    pose_type: str = "PoseStamped"
    stamp_start_s: float = 0.0  # the bag's stamps start here (ROS time); the files keep the simulator's clock


@dataclass(frozen=True)
class SimulationSummary:
    simulation: sim_mod.Simulation
    pairs: dict  # left / right single-support pairs at the given support threshold


def changed_parameters(robot: Robot, params, amounts: dict[str, float]):
    """``params`` with ``amounts`` added ({``JOINT.vx``: m or rad}); an unknown name is a one-line error."""
    import numpy as np

    out = np.array(params, float)
    names = robot.model.param_names
    for name, amount in amounts.items():
        if name not in names:
            blocks = sorted({n.rsplit(".", 1)[0] for n in names})
            raise InputError(f"--change {name}: no such parameter; use JOINT.COMPONENT with a joint of the chains "
                             f"({', '.join(blocks[:6])}, ...) and a component vx vy vz wx wy wz")
        out[names.index(name)] += amount
    return out


def run(robot_name: str | os.PathLike, gait: sim_mod.Gait, noise: sim_mod.Noise, seed: int, actual: str,
        out: str | os.PathLike, options: pairs.PairOptions = pairs.PairOptions(),
        bag: BagFormat | None = None, motion: str | os.PathLike | None = None,
        change: tuple[float, dict[str, float]] | None = None, physics: "PhysicsOptions | None" = None,
        progress: Callable[[str], None] | None = None, deform_seed: int | None = None) -> SimulationSummary:
    """Simulate ``robot_name`` (a shipped robot or a folder with robot.json) and write the logs into ``out``
    (replaced as a whole), and a ROS 2 bag of them with ``bag``. ``actual``: ``table`` (the robot's
    actual_parameters), ``random`` or ``auto`` (the table where the setup has one, else random). With ``motion`` (a ``motion.csv`` of ``poecal plan``) the robot executes
    that motion instead of walking the ``gait`` (of which only the camera rate is used). With ``change = (t_s,
    {parameter: amount})`` the robot's joint origins change by those amounts (m, rad; names as
    ``JOINT.vx``) at ``t_s``, as after a knock (``changed.urdf``, the ``changed`` column of the truth). With
    ``physics`` (:class:`poecal.physics.engine.PhysicsOptions`) the robot walks or executes the motion under
    MuJoCo's contact physics instead (``foot_wrenches.csv``, ``physics_phases.parquet``; ``progress`` is told of
    the simulated time). ``deform_seed`` draws the random deformation apart from the noise's ``seed``."""
    results.check_destination(out, [motion] if motion is not None else [], "simulation")
    if physics is not None:
        if change:
            raise InputError("--change-at: a change during the walk is simulated by the kinematic engine only; "
                             "leave out --engine mujoco or --change-at")
        from ..physics import engine as physics_engine
        from ..physics import walk as physics_walk

        physics_engine.require_mujoco()
    robot = Robot.load(datasets.robot_spec(robot_name))
    if actual == "auto":
        actual = "table" if robot.spec.actual_parameters is not None else "random"
    if deform_seed is not None and actual != "random":
        raise InputError(f"{option('deform_seed')} draws a random deformation; give {option('actual', 'random')} "
                         "with it (this setup's actual robot is its actual_parameters table)")
    params = robot.actual_parameters() if actual == "table" else \
        sim_mod.random_actual(robot.model, seed if deform_seed is None else deform_seed)
    if physics is not None:
        planned = motion_mod.read_motion(motion, robot.model.expansion(robot.joint_names).inputs) if motion is not None else None
        sim = physics_walk.simulate_physics(robot, None if planned is not None else gait, noise, seed, params,
                                            physics, motion=planned, camera_rate_hz=gait.camera_rate_hz,
                                            progress=progress)
    elif motion is not None:
        planned = motion_mod.read_motion(motion, robot.model.expansion(robot.joint_names).inputs)
        sim = sim_mod.simulate_motion(robot, planned, noise, seed, params, camera_rate_hz=gait.camera_rate_hz)
    else:
        after = None
        if change:
            after = (change[0], changed_parameters(robot, params, change[1]))
        sim = sim_mod.simulate(robot, gait, noise, seed, params, change=after)
    wd = pairs.walking_pairs(sim.joint_log(), sim.pose_log(), robot.support, options)
    with results.writing(out, "simulation") as w:
        sim_mod.write(sim, w.folder, {"actual": actual,
                                      "deform_seed": (seed if deform_seed is None else deform_seed)
                                      if actual == "random" else None})
        if bag is not None:
            rosbag.write(w.folder / "bag", sim.joint_log(), sim.pose_log(), pose_type=bag.pose_type,
                         storage=bag.storage, stamp_offset_s=bag.stamp_start_s)
        for name in sorted(os.listdir(w.folder)):
            w.path(name)
    return SimulationSummary(sim, wd.summary["pairs"])
