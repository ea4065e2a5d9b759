"""The walking pipeline from files or memory: logs -> support phases -> pairs -> the solver's observations.

:func:`prepare` reads the files named by :class:`Inputs` and hands the logs to :func:`prepare_logs`, which the
simulator, the studies and the clock search call directly; :func:`read_walk` takes a new walk through the same
pipeline with a calibration's recorded pair options (validation, monitoring).
"""

from __future__ import annotations

import functools

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError, option
from ..geometry.chain import Model, rigid_inverse
from ..geometry.robot import Robot, RobotSpec
from ..options import COMPLIANCE, CONTACT, NOISE_RATIOS, ODOMETRY_FRAMES
from ..walking import data, pairs, rosbag
from . import evaluate, solve
from .problem import Observations, Problem

__all__ = ["MIN_PAIRS", "PAIRS_NOTES", "Inputs", "Prepared", "WalkSource", "read_logs", "prepare_logs", "prepare",
           "read_walk", "pair_errors", "truth_errors", "anchored_pairs", "first_frame_poses", "phase_motions", "nominal_noise_scale"]

MIN_PAIRS = 12  # below this a 90-parameter fit is not worth attempting


# pair strategies that do not match the odometry's noise: allowed, with the reason to reconsider
PAIRS_NOTES = {
    ("span", "increment"): "span pairs of frame-to-frame odometry share increments, which least squares does not "
                           "model: the reported std is optimistic; consecutive pairs carry the same information",
    ("consecutive", "pose"): "consecutive pairs of per-pose odometry share frames, and 1/30 s apart carry little "
                             f"signal; {option('strategy', 'anchored')} models per-pose noise exactly",
    ("span", "pose"): "span pairs of per-pose odometry share frames: the reported std is optimistic; "
                      f"{option('strategy', 'anchored')} models per-pose noise exactly",
}


@dataclass(frozen=True)
class Inputs:
    """What ``poecal calibrate`` reads: the robot, its logs, and how they become pairs."""

    robot: RobotSpec
    joints: Path | None = None
    poses: Path | None = None
    bag: "rosbag.BagSource | None" = None  # instead of joints and poses: a ROS 2 bag
    pairs: pairs.PairOptions = field(default_factory=pairs.PairOptions)
    time_unit: str = "s"  # of both logs' stamps: s, ms, us, ns
    clock_offset_search_s: float | None = None  # estimate the camera's lag within this distance of the given one
    estimate_odometry_scale: bool = False  # estimate the odometry's scale (from pairs.odometry_scale on)
    odometry_frame: str = "auto"  # auto: find the odometry's frame on the camera link, apply it when large; urdf
    noise_ratio: str = "auto"  # auto: the rotation-to-translation noise ratio from the walk when far off; stated
    compliance: str = "auto"  # joint compliance: off, on (every loaded joint), auto (the joints cross-validation keeps)
    wrenches: Path | None = None  # the floor's wrench on each sole (compliance torques, else quasi-static; contact)
    contact: str = "auto"  # a sole moving with its wrench: off, on, auto (kept where cross-validation says so)

    def __post_init__(self):
        if (self.bag is None) == (self.joints is None or self.poses is None):
            raise InputError("give the joint log and the camera poses, or a bag (not both)")
        if self.odometry_frame not in ODOMETRY_FRAMES:
            raise InputError(f"{option('odometry_frame')} {self.odometry_frame!r}: use {' or '.join(ODOMETRY_FRAMES)}")
        if self.noise_ratio not in NOISE_RATIOS:
            raise InputError(f"noise_ratio {self.noise_ratio!r}: use {' or '.join(NOISE_RATIOS)}")
        if self.compliance not in COMPLIANCE:
            raise InputError(f"{option('compliance')} {self.compliance!r}: use {', '.join(COMPLIANCE)}")
        if self.contact not in CONTACT:
            raise InputError(f"{option('contact')} {self.contact!r}: use {', '.join(CONTACT)}")
        if self.wrenches is not None and self.compliance == "off" and self.contact == "off":
            raise InputError(f"{option('wrenches')} loads the joints' compliance and moves the soles, which "
                             f"{option('compliance', 'off')} and {option('contact', 'off')} turn off: give either "
                             f"auto or on, or drop {option('wrenches')}")
        if self.contact == "on" and self.pairs.strategy == "anchored":
            raise InputError(f"{option('contact', 'on')} models the sole's motion between the frames of relative "
                             f"pairs; use {option('strategy', 'consecutive')} or give {option('contact', 'off')}")
        if self.contact == "on" and self.wrenches is None:
            raise InputError(f"{option('contact', 'on')} moves the soles with their measured wrenches: give "
                             f"{option('wrenches')} FILE")

    def files(self) -> list[Path]:
        return [p for p in (self.robot.urdf, self.joints, self.poses, self.bag and self.bag.path, self.wrenches)
                if p is not None]

    def describe(self) -> str:
        return self.bag.path.name if self.bag is not None else f"{self.joints.name}, {self.poses.name}"

    def to_json(self) -> dict:
        return {"robot": self.robot.to_json(), "joints": str(self.joints) if self.joints else None,
                "poses": str(self.poses) if self.poses else None,
                "bag": {**asdict(self.bag), "path": str(self.bag.path)} if self.bag else None,
                "pairs": asdict(self.pairs), "time_unit": self.time_unit,
                "clock_offset_search_s": self.clock_offset_search_s, "odometry_frame": self.odometry_frame,
                "noise_ratio": self.noise_ratio, "compliance": self.compliance,
                "wrenches": str(self.wrenches) if self.wrenches else None, "contact": self.contact}


@dataclass(frozen=True, eq=False)
class Prepared:
    """The robot setup and the measurement pairs, ready to solve."""

    robot: Robot
    walking: pairs.WalkingData
    observations: Observations
    joints: data.JointLog  # the joint log read, for re-synchronisation (clock offset search)
    poses: data.PoseLog
    inputs: Inputs | None = None

    @property
    def model(self) -> Model:
        return self.robot.model

    @property
    def options(self) -> pairs.PairOptions:
        return self.walking.options

    @functools.cached_property
    def anchored(self) -> pairs.PairTable:
        """The walk paired anew as anchored pairs (:func:`anchored_pairs`), once: the odometry's frame, the noise
        and the fixed-sole test all read them. Its support phases and dropped frames are the walk's."""
        return pairs.paired_again(self.walking, self.joints, self.poses,
                                  replace(self.options, strategy="anchored", odometry="pose"))


def read_logs(inputs: Inputs, robot: Robot) -> tuple[data.JointLog, data.PoseLog, dict]:
    """The joint log and camera poses of ``inputs`` (files or a bag), with the columns ``robot`` needs, and an
    account of the source (the bag's topics, counts and what was skipped)."""
    names = list(robot.joint_names) + [j for j in robot.leg_joint_names if j not in robot.joint_names]
    keep = list(inputs.pairs.contacts) if inputs.pairs.contacts else []
    if inputs.bag is not None:
        if keep:
            raise InputError(f"{inputs.bag.path}: {option('contacts')} are read from a joint log, not a bag")
        walk = rosbag.read(inputs.bag, names, frozen=robot.spec.freeze, angular=robot.angular_joints,
                           mimic=robot.mimic)
        return walk.joints, walk.poses, walk.report
    joints = data.read_joints(inputs.joints, names, frozen=robot.spec.freeze, angular=robot.angular_joints,
                              keep=keep, time_unit=inputs.time_unit, mimic=robot.mimic)
    poses = data.read_poses(inputs.poses, time_unit=inputs.time_unit)
    return joints, poses, {"joints": str(inputs.joints), "poses": str(inputs.poses)}


def prepare_logs(robot: Robot, joints: data.JointLog, poses: data.PoseLog,
                 options: pairs.PairOptions = pairs.PairOptions(), inputs: Inputs | None = None,
                 source: dict | None = None) -> Prepared:
    """The walking pipeline from memory: logs -> support phases -> pairs -> the solver's observations."""
    wd = pairs.walking_pairs(joints, poses, robot.support, options)
    if source is not None:
        wd.summary["source"] = source
    n = len(wd.pairs)
    if n < MIN_PAIRS:
        c = wd.pairs.counts()
        raise InputError(f"{poses.path}: only {n} single-support pair(s) (left {c['left']}, right {c['right']}); "
                         f"need at least {MIN_PAIRS}: check {option('epsilon_m')} ({options.epsilon_m} m), the "
                         f"foot links and {option('clock_offset_s')}, give the feet's contact or force columns with "
                         f"{option('contacts')} if the pelvis barely rises over the stance foot, or record a longer "
                         "walk")
    return Prepared(robot, wd, Observations.from_walking(wd, robot.model), joints, poses, inputs)


def prepare(inputs: Inputs) -> Prepared:
    """Read the URDF and the logs of ``inputs`` and run the walking pipeline."""
    robot = Robot.load(inputs.robot)
    joints, poses, source = read_logs(inputs, robot)
    return prepare_logs(robot, joints, poses, inputs.pairs, inputs, source)


@dataclass(frozen=True)
class WalkSource:
    """A new walk: its joint log and camera poses, or a bag (``rosbag.BagSource``)."""

    joints: Path | None = None
    poses: Path | None = None
    bag: object | None = None
    time_unit: str = "s"


def read_walk(spec: RobotSpec, walk: WalkSource, robot: Robot, options: pairs.PairOptions,
              say: Callable[[str], None] = lambda _m: None) -> tuple[Prepared, dict]:
    """A new walk through the walking pipeline with a calibration's pair ``options`` on the robot of ``spec``
    (loaded as ``robot``): ``(prepared, source)``."""
    inputs = Inputs(robot=spec, joints=walk.joints, poses=walk.poses, bag=walk.bag, pairs=options,
                    time_unit=walk.time_unit)
    say(f"reading {inputs.describe()}")
    joints, poses, source = read_logs(inputs, robot)
    return prepare_logs(robot, joints, poses, options, inputs, source), source


def pair_errors(prep: Prepared, params) -> tuple[np.ndarray, np.ndarray]:
    """(position mm, orientation mrad) errors of ``params`` on every training pair, in table order."""
    t = prep.walking.pairs
    pos, rot = np.zeros(len(t)), np.zeros(len(t))
    for foot, chain in prep.model.chains.items():
        m = t.foot == foot
        qa, qb, dg = t.select(m).arrays(chain.joint_names)
        pos[m], rot[m] = evaluate.pair_errors(chain, qa, qb, dg, params)
    return pos, rot


def truth_errors(prep: Prepared, params, true_params) -> tuple[np.ndarray, np.ndarray]:
    """(position mm, orientation mrad) errors of ``params`` against the true model ``true_params`` (a
    simulation's actual robot) on every pair's configurations, in table order: no odometry noise in them."""
    t = prep.walking.pairs
    pos, rot = np.zeros(len(t)), np.zeros(len(t))
    for foot, chain in prep.model.chains.items():
        m = t.foot == foot
        qa, qb, _ = t.select(m).arrays(chain.joint_names)
        if len(qa):
            pos[m], rot[m] = evaluate.model_errors(chain, qa, qb, params, true_params)
    return pos, rot


def anchored_pairs(prep: Prepared) -> pairs.PairTable:
    """``prep``'s walk paired anew as anchored pairs: every used frame of each single-support phase against the
    phase's first (in frame order within each phase), whatever pairs ``prep`` itself holds."""
    return prep.anchored


def first_frame_poses(chain, frame_a: np.ndarray, q_a: np.ndarray, params: np.ndarray | None = None) -> np.ndarray:
    """(N, 4, 4) ``g(q_a)`` of anchored pairs through ``chain`` at ``params``, once per distinct first frame (a
    phase's pairs all share theirs)."""
    first, pick = np.unique(frame_a, return_index=True)
    return chain.fk(q_a[pick], params).reshape(-1, 4, 4)[np.searchsorted(first, frame_a)]


def phase_motions(prep: Prepared, params: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(A, B, phase)``: every used frame of each single-support phase against the phase's first
    (:func:`anchored_pairs`), as the odometry measured its motion (``A``) and as the chain with ``params``
    (default nominal) predicts the camera link's (``B``), (N, 4, 4) each, and each frame's phase (N,)."""
    t = anchored_pairs(prep)
    A, B, phase = [], [], []
    for foot, chain in prep.model.chains.items():
        sel = t.select((t.foot == foot) & (t.frame_a != t.frame_b))
        if len(sel):
            qa, qb, dg = sel.arrays(chain.joint_names)
            A.append(dg)
            Ga = first_frame_poses(chain, sel.frame_a, qa, params)
            B.append(rigid_inverse(Ga) @ chain.fk(qb, params).reshape(-1, 4, 4))
            phase.append(sel.phase)
    if not A:
        return np.zeros((0, 4, 4)), np.zeros((0, 4, 4)), np.zeros(0, np.int64)
    return np.concatenate(A), np.concatenate(B), np.concatenate(phase)


def nominal_noise_scale(robot: Robot, joints: data.JointLog, poses: data.PoseLog, options: pairs.PairOptions,
                        settings: solve.Settings) -> float:
    """The residuals' size at nominal in units of the stated noise (median pair, robust to outliers)."""
    prep = prepare_logs(robot, joints, poses, options)
    prob = Problem.build(robot.model, prep.observations, settings.sigma_rot_rad, settings.sigma_trans_m,
                         compile=settings.compiled)
    u = np.concatenate(list(prob.pair_norms(robot.model.nominal, prob.workspace()).values()))
    return solve.robust_noise_scale(u)
