"""The ``poecal simulate`` job: a walk of an "actual" robot, written in poecal's input formats, with the pair
count the walking pipeline finds in it."""

from __future__ import annotations

import os
from dataclasses import dataclass

from .. import datasets
from .. import simulate as sim_mod
from ..geometry.robot import Robot
from ..outputs import results
from ..walking import pairs, rosbag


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


def run(robot_name: str | os.PathLike, gait: sim_mod.Gait, noise: sim_mod.Noise, seed: int, actual: str,
        out: str | os.PathLike, options: pairs.PairOptions = pairs.PairOptions(),
        bag: BagFormat | None = None) -> SimulationSummary:
    """Simulate ``robot_name`` (a shipped robot or a folder with robot.json) and write the logs into ``out``
    (replaced as a whole), and a ROS 2 bag of them with ``bag``. ``actual``: ``table`` (the robot's
    actual_parameters) or ``random``."""
    results.check_destination(out)
    robot = Robot.load(datasets.robot_spec(robot_name))
    params = robot.actual_parameters() if actual == "table" else sim_mod.random_actual(robot.model, seed)
    sim = sim_mod.simulate(robot, gait, noise, seed, params)
    wd = pairs.walking_pairs(sim.joint_log(), sim.pose_log(), robot.support, options)
    with results.writing(out, "simulation") as w:
        sim_mod.write(sim, w.folder)
        if bag is not None:
            rosbag.write(w.folder / "bag", sim.joint_log(), sim.pose_log(), pose_type=bag.pose_type,
                         storage=bag.storage, stamp_offset_s=bag.stamp_start_s)
        for name in sorted(os.listdir(w.folder)):
            w.path(name)
    return SimulationSummary(sim, wd.summary["pairs"])
