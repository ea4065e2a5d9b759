"""A kinematic walk and the virtual measurements of an "actual" robot (the paper's Fig. 3 pipeline).

1. **Gait**: footsteps along a path (circle, straight, turn in place), foot yaw following the heading; each
   step is a single-support phase (the swing foot lifted with a smooth profile) then a double-support phase;
   the pelvis moves at constant height along the path with lateral sway toward the stance foot, optional
   pelvis tilt.
2. **Joint angles** by numerical inverse kinematics of both legs on the *nominal* model (what the robot's
   controller commands), batched over all samples (Newton steps on ``Function.map``), within joint limits.
3. **Measurements** from the *actual* model: during single support the stance sole is fixed in the world;
   when a foot lands it becomes the reference, its world pose following from the actual kinematics at that
   instant; the camera's world pose is ``W_sole @ g_actual(q(t))``.
4. **Noise**: increment noise integrated into the trajectory (the paper's uniform model, or Gaussian), gross
   outliers on a fraction of increments, independent per-pose noise (keyframe odometry), encoder noise and
   quantisation, a constant camera clock offset.
"""

from __future__ import annotations

import csv
import io
import json
import os
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from . import files
from .errors import InputError, option
from .inverse_kinematics import solve_ik
from .geometry import lie, urdf
from .geometry.chain import COMPONENT_UNITS, COMPONENTS, Chain, Model
from .geometry.robot import Robot
from .options import NOISE_PRESETS, PAPER_NOISE_HALF_WIDTH_ROT_RAD, PAPER_NOISE_HALF_WIDTH_TRANS_M, PATTERNS
from .walking import data
from .walking.motion import minimum_jerk

__all__ = ["REFERENCE_LEG_HEIGHT_M", "random_actual", "Gait", "step_factors", "gait_poses", "Noise",
           "increment_noise", "Simulation", "simulate", "ik_walk", "measure", "camera_noise", "encoders", "simulate_motion",
           "true_parameter_table", "write_joint_csv", "write", "TrackerSimulation", "random_postures",
           "simulate_tracker"]

#: DYROS-JET's pelvis height over its soles with straight legs [m]: the gait's default lengths are for it.
REFERENCE_LEG_HEIGHT_M = 0.8939



def random_actual(model: Model, seed: int, trans_m: float = 0.005, rot_rad: float = 0.010,
                  blocks: tuple[str, ...] | None = None) -> np.ndarray:
    """Nominal plus a seeded uniform perturbation (+-rot_rad per rotation axis, +-trans_m per translation axis)
    of every joint origin (all blocks by default)."""
    rng = np.random.default_rng(seed)
    p = model.nominal.copy().reshape(-1, 6)
    for i, b in enumerate(model.blocks):
        if blocks is None or b in blocks:
            p[i, :3] += rng.uniform(-rot_rad, rot_rad, 3)
            p[i, 3:] += rng.uniform(-trans_m, trans_m, 3)
    return p.reshape(-1)


# ----------------------------------------------------------------------------------------------------------------
# gait


@dataclass(frozen=True)
class Gait:
    pattern: str = "circle"
    duration_s: float = 15.0
    radius_m: float = 1.0  # circle radius
    step_length_m: float = 0.12  # footstep to footstep along the path
    turn_step_rad: float = 0.20  # heading change per step for "turn"
    single_support_s: float = 0.6
    double_support_s: float = 0.2
    step_height_m: float = 0.10
    pelvis_height_m: float | None = None  # default: 0.9 x straight-leg height
    foot_spacing_m: float | None = None  # lateral distance between the feet; default: the hips' spacing
    sway_m: float = 0.03
    tilt_rad: float = 0.0  # amplitude of pelvis roll/pitch oscillation
    joint_rate_hz: float = 200.0
    camera_rate_hz: float = 30.0
    jitter: float = 0.1  # per-step random variation of step length and lift (seeded)
    upper_body_rad: float = 0.0  # amplitude of a slow oscillation of the torso/neck joints on the camera path
    scale_to_robot: bool = True  # step length, lift and sway in proportion to the robot's leg (DYROS-JET: 1)

    def __post_init__(self):
        if self.pattern not in PATTERNS:
            raise InputError(f"unknown walking pattern {self.pattern!r}; use one of {', '.join(PATTERNS)}")
        for k in ("duration_s", "single_support_s", "double_support_s", "joint_rate_hz", "camera_rate_hz"):
            if not getattr(self, k) > 0:
                raise InputError(f"gait option {k} must be positive, got {getattr(self, k)}")

    @property
    def cycle_s(self) -> float:
        return self.single_support_s + self.double_support_s

    def for_leg(self, leg_height_m: float) -> "Gait":
        """The gait for a robot whose pelvis stands ``leg_height_m`` above its soles with straight legs: the
        lengths in proportion to DYROS-JET's (for which the defaults are set), to 1 %."""
        if not self.scale_to_robot:
            return self
        k = round(leg_height_m / REFERENCE_LEG_HEIGHT_M, 2)
        return replace(self, step_length_m=self.step_length_m * k, step_height_m=self.step_height_m * k,
                       sway_m=self.sway_m * k, scale_to_robot=False)


def _path(gait: Gait, s: np.ndarray):
    """Pelvis path point (x, y) and heading at arc parameter s."""
    s = np.asarray(s, float)
    if gait.pattern == "circle":
        a = s / gait.radius_m
        return np.c_[gait.radius_m * np.sin(a), gait.radius_m * (1 - np.cos(a))], a
    if gait.pattern == "straight":
        return np.c_[s, np.zeros_like(s)], np.zeros_like(s)
    heading = s * gait.turn_step_rad / gait.step_length_m
    return np.zeros((s.size, 2)), heading


def _planar_pose(xy, yaw, z):
    T = np.tile(np.eye(4), (len(yaw), 1, 1))
    c, s = np.cos(yaw), np.sin(yaw)
    T[:, 0, 0], T[:, 0, 1], T[:, 1, 0], T[:, 1, 1] = c, -s, s, c
    T[:, 0, 3], T[:, 1, 3], T[:, 2, 3] = xy[:, 0], xy[:, 1], z
    return T


def step_factors(gait: Gait, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per-step multipliers of step length and lift height, uniform in 1 +- gait.jitter (seeded), so that
    walks with different seeds are different walks."""
    n = int(np.ceil(gait.duration_s / gait.cycle_s)) + 2
    rng = np.random.default_rng([seed, 7919])  # a stream of its own: noise draws do not shift the gait
    return 1 + gait.jitter * rng.uniform(-1, 1, n), 1 + gait.jitter * rng.uniform(-1, 1, n)


def gait_poses(gait: Gait, t: np.ndarray, pelvis_height_m: float, foot_spacing_m: float,
               factors: tuple[np.ndarray, np.ndarray] | None = None):
    """World poses of pelvis, left and right sole at times ``t``, and the stance label and step index.

    Timeline: an initial double support, then cycles of (single support, double support); the right foot
    swings first. Step k (k = 1, 2, ...) lands footstep k at arc ``S_k`` (the sum of the step lengths) at the
    end of its single support. ``factors`` scale each step's length and lift (see :func:`step_factors`).
    """
    t = np.asarray(t, float)
    L, T, tss, tds = gait.step_length_m, gait.cycle_s, gait.single_support_s, gait.double_support_s
    n_steps = int(np.ceil(np.max(t, initial=0) / T)) + 2
    f_len, f_lift = factors if factors is not None else (np.ones(n_steps), np.ones(n_steps))
    if f_len.size < n_steps:
        raise ValueError(f"need {n_steps} step factors, got {f_len.size}")
    S_arc = np.r_[0.0, np.cumsum(L * f_len[1:n_steps])]  # arc of footstep k (0: initial stance)
    w = foot_spacing_m / 2
    tau = (t - tds) / T  # cycles since the first lift-off
    k = np.floor(np.maximum(tau, 0)).astype(int) + 1  # current step number (>= 1)
    within = np.where(tau >= 0, (tau - (k - 1)) * T, -1.0)  # seconds since this step's lift-off
    swinging = (within >= 0) & (within < tss)
    right_swings = (k % 2) == 1

    def foot_arc(step):  # arc of footstep `step` (0 = initial stance of both feet)
        return S_arc[np.clip(step, 0, S_arc.size - 1)]

    # latest landed footstep of each foot: right feet are odd steps, left even; the initial stance is step 0
    landed = np.where(within >= tss, k, k - 1)  # steps completed at t
    landed = np.where(tau < 0, 0, landed)
    last_right = np.where(landed % 2 == 1, landed, landed - 1)
    last_left = np.where(landed % 2 == 0, landed, landed - 1)
    last_right = np.maximum(last_right, 0)
    last_left = np.maximum(last_left, 0)
    alpha = np.where(swinging, minimum_jerk(within / tss), 0.0)
    height_k = gait.step_height_m * f_lift[np.clip(k, 0, f_lift.size - 1)]
    lift = np.where(swinging, height_k * np.sin(np.pi * np.clip(within / tss, 0, 1)) ** 2, 0.0)

    def foot(side_sign, last, swings_now):
        s_from, s_to = foot_arc(last), foot_arc(k)
        s_from_xy, yaw_from = _path(gait, s_from)
        s_to_xy, yaw_to = _path(gait, s_to)
        a = np.where(swings_now, alpha, 0.0)[:, None]
        off_from = np.c_[-np.sin(yaw_from), np.cos(yaw_from)] * side_sign * w
        off_to = np.c_[-np.sin(yaw_to), np.cos(yaw_to)] * side_sign * w
        xy = (1 - a) * (s_from_xy + off_from) + a * (s_to_xy + off_to)
        yaw = (1 - a[:, 0]) * yaw_from + a[:, 0] * yaw_to
        z = np.where(swings_now, lift, 0.0)
        return _planar_pose(xy, yaw, z)

    T_right = foot(-1.0, last_right, swinging & right_swings)
    T_left = foot(+1.0, last_left, swinging & ~right_swings)

    # pelvis: at the midpoint of the feet after each landing, moving steadily between; smooth first cycle
    knots = 0.5 * (S_arc[:-1] + S_arc[1:])  # midpoint after landing k = 1, 2, ... at tau = k
    s_p = np.where(tau >= 1, np.interp(tau, np.arange(1, knots.size + 1), knots), knots[0] * np.clip(tau, 0, 1) ** 2)
    xy, yaw = _path(gait, s_p)
    mid = tss / (2 * T)
    ramp = np.clip(tau / 0.5, 0, 1)
    sway = gait.sway_m * ramp * np.sin(np.pi * (tau - mid + 0.5))  # + toward the left foot, peaks mid-stance
    xy = xy + np.c_[-np.sin(yaw), np.cos(yaw)] * sway[:, None]
    T_pelvis = _planar_pose(xy, yaw, np.full(t.size, pelvis_height_m))
    if gait.tilt_rad:
        roll = gait.tilt_rad * ramp * np.sin(np.pi * tau)
        pitch = 0.5 * gait.tilt_rad * ramp * np.sin(2 * np.pi * tau)
        T_pelvis[:, :3, :3] = T_pelvis[:, :3, :3] @ np.asarray(lie.exp_so3(np.c_[roll, pitch, 0 * roll]))
    stance = np.where(~swinging, "double", np.where(right_swings, "left", "right"))
    return T_pelvis, T_left, T_right, stance, k, within


# ----------------------------------------------------------------------------------------------------------------
# noise


@dataclass(frozen=True)
class Noise:
    """Measurement noise. Rotation in rad, translation in m, per axis."""

    increment: str = "none"  # none | uniform | gaussian: dg_noisy = dg e^[xi_e], integrated into the poses
    increment_rot: float = 0.0  # uniform: half-width; gaussian: std
    increment_trans: float = 0.0
    outlier_fraction: float = 0.0  # increments with a gross error on top
    outlier_rot: float = 0.02
    outlier_trans: float = 0.02
    pose_rot_std: float = 0.0  # independent per-pose noise T_noisy = T e^[xi] (keyframe odometry)
    pose_trans_std: float = 0.0
    encoder_std_rad: float = 0.0
    encoder_resolution_rad: float = 0.0  # quantisation step (0: none)
    clock_offset_s: float = 0.0  # the camera clock lags: stamp = true time - offset

    @classmethod
    def preset(cls, name: str) -> "Noise":
        if name == "none":
            return cls()
        if name == "paper":  # +-0.1 mrad per rotation axis, +-0.2 mm per translation axis, uniform
            return cls(increment="uniform", increment_rot=PAPER_NOISE_HALF_WIDTH_ROT_RAD,
                       increment_trans=PAPER_NOISE_HALF_WIDTH_TRANS_M)
        if name == "gaussian":
            return cls(increment="gaussian", increment_rot=1e-4, increment_trans=2e-4)
        if name == "keyframe":
            return cls(pose_rot_std=2e-4, pose_trans_std=5e-4)
        raise InputError(f"unknown noise preset {name!r}; use one of {', '.join(NOISE_PRESETS)}")

    def __post_init__(self):
        if self.increment not in ("none", "uniform", "gaussian"):
            raise InputError(f"unknown increment noise {self.increment!r}; use none, uniform or gaussian")
        if not 0 <= self.outlier_fraction <= 1:
            raise InputError(f"outlier fraction must be in [0, 1], got {self.outlier_fraction}")


def increment_noise(noise: Noise, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 6) twists ``xi_e`` applied on the right of each camera increment."""
    xi = np.zeros((n, 6))
    if noise.increment == "uniform":
        xi[:, :3] = rng.uniform(-noise.increment_rot, noise.increment_rot, (n, 3))
        xi[:, 3:] = rng.uniform(-noise.increment_trans, noise.increment_trans, (n, 3))
    elif noise.increment == "gaussian":
        xi[:, :3] = rng.normal(0, noise.increment_rot, (n, 3))
        xi[:, 3:] = rng.normal(0, noise.increment_trans, (n, 3))
    if noise.outlier_fraction > 0:
        hit = rng.random(n) < noise.outlier_fraction
        m = int(hit.sum())
        signs = rng.choice([-1.0, 1.0], (m, 6))
        xi[hit, :3] += signs[:, :3] * noise.outlier_rot * rng.uniform(0.5, 1.0, (m, 3))
        xi[hit, 3:] += signs[:, 3:] * noise.outlier_trans * rng.uniform(0.5, 1.0, (m, 3))
    return xi


# ----------------------------------------------------------------------------------------------------------------
# the simulation


@dataclass(frozen=True, eq=False)
class Simulation:
    robot: Robot
    gait: Gait | None  # None: a planned motion (simulate_motion)
    noise: Noise
    seed: int
    actual: np.ndarray  # actual parameter vector (robot.model's layout)
    joint_time_s: np.ndarray
    joint_q: np.ndarray  # (N, n) logged (with encoder noise), robot.joint_names order
    camera_time_s: np.ndarray  # stamps on the camera clock
    T_world_camera: np.ndarray  # measured (noisy)
    truth_q: np.ndarray  # (M, n) exact joint angles at the camera frames
    truth_T_world_camera: np.ndarray  # noise-free camera poses
    reference_foot: np.ndarray  # (M,) which sole is fixed in the world at each frame
    stance: np.ndarray  # (M,) the gait's stance label at each frame
    increment_xi: np.ndarray  # (M - 1, 6) injected increment noise, frame k -> k + 1
    pose_xi: np.ndarray  # (M, 6) injected per-pose noise
    change: tuple[float, np.ndarray] | None = None  # (t_s, actual parameters from then on)
    signals: dict = field(default_factory=dict)  # extra joint-log columns at the joint stamps (contact forces)
    engine: str = "kinematic"
    physics: dict | None = None  # the physics engine's settings and what it did (poecal.physics)
    tables: dict = field(default_factory=dict)  # extra files: name -> columns (foot wrenches, per-phase physics)

    @property
    def joint_rate_hz(self) -> float:
        if self.gait is not None:
            return self.gait.joint_rate_hz
        return float(1.0 / np.median(np.diff(self.joint_time_s)))

    @property
    def camera_rate_hz(self) -> float:
        if self.gait is not None:
            return self.gait.camera_rate_hz
        return float(1.0 / np.median(np.diff(self.camera_time_s)))

    def joint_ranges(self) -> dict[str, float]:
        return {j: float(np.ptp(self.truth_q[:, i])) for i, j in enumerate(self.robot.joint_names)}

    def joint_log(self) -> data.JointLog:
        """The logged joint angles, as :func:`poecal.walking.data.read_joints` would read them from ``joints.csv``."""
        return data.JointLog(Path("simulated-joints"), self.joint_time_s, self.robot.joint_names, self.joint_q,
                             signals=dict(self.signals))

    def pose_log(self) -> data.PoseLog:
        """The measured camera poses, as :func:`poecal.walking.data.read_poses` would read them from ``camera.tum``."""
        return data.PoseLog(Path("simulated-camera"), self.camera_time_s, self.T_world_camera)


def simulate(robot: Robot, gait: Gait = Gait(), noise: Noise = Noise(), seed: int = 1,
             actual: np.ndarray | None = None, change: tuple[float, np.ndarray] | None = None) -> Simulation:
    """Walk the robot and measure it: the joint log (nominal IK) and the camera trajectory (actual model;
    with ``change = (t_s, actual_after)`` the robot's kinematics become ``actual_after`` from ``t_s`` on, as
    after a knock: the support sole stays where it is, the body above it deforms)."""
    rng = np.random.default_rng(seed)
    actual = robot.actual_parameters() if actual is None else np.asarray(actual, float)
    legs = robot.legs
    left_leg, right_leg = legs.chains["left"], legs.chains["right"]
    robot.check_no_mimic(robot.leg_joint_names, "the gait's inverse kinematics moves each leg joint on its own; "
                         f"simulate a motion that keeps the coupling ({option('motion', 'motion.csv')}) instead")
    # standing reference from the nominal zero pose: hip spacing and straight-leg height
    T0l, T0r = left_leg.fk(np.zeros(left_leg.n_joints)), right_leg.fk(np.zeros(right_leg.n_joints))
    # the gait walks the soles' frame (x forward, z up); a pelvis link turned from it (iCub's root_link faces
    # backwards) is the gait's pelvis turned by the soles' orientation in it at the zero posture
    X_pw = np.eye(4)
    if not np.allclose(T0l[:3, :3], np.eye(3), atol=1e-9):
        X_pw[:3, :3] = T0l[:3, :3]
        T0l, T0r = np.linalg.inv(X_pw) @ T0l, np.linalg.inv(X_pw) @ T0r
    leg_height = float(-(T0l[2, 3] + T0r[2, 3]) / 2)
    gait = gait.for_leg(leg_height)
    spacing = gait.foot_spacing_m if gait.foot_spacing_m is not None else float(T0l[1, 3] - T0r[1, 3])

    t_joint = np.arange(0.0, gait.duration_s + 1e-12, 1.0 / gait.joint_rate_hz)
    t_cam = np.arange(0.0, gait.duration_s + 1e-12, 1.0 / gait.camera_rate_hz)
    t_all = np.concatenate([t_joint, t_cam])
    # the pelvis 10 % below straight legs, or less deep where a robot's joint limits need it (G1's ankles)
    crouches = [gait.pelvis_height_m] if gait.pelvis_height_m is not None else \
        [c * leg_height for c in (0.90, 0.92, 0.94, 0.96)]
    for k, height in enumerate(crouches):
        Tp, Tl, Tr, stance_all, step, within = gait_poses(gait, t_all, height, spacing, step_factors(gait, seed))
        inv_p = X_pw @ np.linalg.inv(Tp)
        goal_l, goal_r = inv_p @ Tl, inv_p @ Tr  # sole in pelvis frame
        try:  # initial guess: the standing pose solved once from a slightly bent knee, then all samples
            q_l = ik_walk(left_leg, robot.description, goal_l)
            q_r = ik_walk(right_leg, robot.description, goal_r)
            break
        except InputError:
            if k == len(crouches) - 1:
                raise
    gait = replace(gait, pelvis_height_m=height)
    names = robot.joint_names
    q_all = np.zeros((t_all.size, len(names)))
    for chain, q in ((left_leg, q_l), (right_leg, q_r)):
        for i, j in enumerate(chain.joint_names):
            q_all[:, names.index(j)] = q[:, i]
    _upper_body(robot, gait, t_all, q_all)
    q_all = robot.couple_mimic(names, q_all)
    nj = t_joint.size
    q_joint, q_cam = q_all[:nj], q_all[nj:]
    stance = stance_all[nj:]
    step_cam, within_cam = step[nj:], within[nj:]

    # reference: the stance foot during single support; in double support the foot that landed last
    ref = np.where(stance == "left", "left", np.where(stance == "right", "right", ""))
    last_landed = np.where(step_cam % 2 == 1, "right", "left")  # step k lands the right foot when k odd
    ref = np.where(ref == "", np.where(within_cam >= gait.single_support_s, last_landed, "both"), ref)
    ref = np.where(ref == "both", "left", ref)  # initial double support: the left sole is the world frame
    after = None
    if change is not None:
        after = (int(np.searchsorted(t_cam, change[0])), np.asarray(change[1], float))
    m = measure(robot, actual, q_cam, ref, noise, rng, after)
    q_log = encoders(q_joint, noise, rng)
    return Simulation(robot, gait, noise, seed, actual, t_joint, q_log, t_cam - noise.clock_offset_s, m[0],
                      q_cam, m[1], ref, stance, m[2], m[3], change)


def measure(robot: Robot, actual: np.ndarray, q_cam: np.ndarray, reference_foot: np.ndarray, noise: Noise,
            rng: np.random.Generator, after: tuple[int, np.ndarray] | None = None
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The camera's measured and true world poses at joint values ``q_cam`` (M, n) of the actual model, the
    sole ``reference_foot[k]`` fixed in the world (its world pose following from the actual kinematics when
    it changes), and the injected increment and per-pose noise: ``(T_meas, T_true, xi_inc, xi_pose)``. With
    ``after = (k, actual_after)`` the frames from ``k`` on see the model ``actual_after``."""
    model = robot.model
    names = robot.joint_names
    act_l, act_r = model.chains["left"], model.chains["right"]
    ql = q_cam[:, [names.index(j) for j in act_l.joint_names]]
    qr = q_cam[:, [names.index(j) for j in act_r.joint_names]]
    g_l, g_r = act_l.fk(ql, actual), act_r.fk(qr, actual)  # sole -> camera
    if after is not None:
        k0, changed = after
        g_l[k0:], g_r[k0:] = act_l.fk(ql[k0:], changed), act_r.fk(qr[k0:], changed)
    ref = reference_foot
    M = q_cam.shape[0]
    W = np.eye(4)
    T_true = np.zeros((M, 4, 4))
    for k in range(M):  # a short sequential scan: the world pose of each new reference sole
        if k > 0 and ref[k] != ref[k - 1]:
            # at the switch, same configuration: W_new = W_old g_old g_new^-1 (camera pose continuous)
            g_old = g_l[k] if ref[k - 1] == "left" else g_r[k]
            g_new = g_l[k] if ref[k] == "left" else g_r[k]
            W = W @ g_old @ np.linalg.inv(g_new)
        T_true[k] = W @ (g_l[k] if ref[k] == "left" else g_r[k])

    T_meas, xi_inc, xi_pose = camera_noise(T_true, noise, rng)
    return T_meas, T_true, xi_inc, xi_pose


def camera_noise(T_true: np.ndarray, noise: Noise, rng: np.random.Generator
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The odometry's measurement of the true camera poses ``T_true`` (M, 4, 4): increment noise (with its
    outliers) integrated along the trajectory, then independent per-pose noise: ``(T_meas, xi_inc, xi_pose)``."""
    M = T_true.shape[0]
    xi_inc = increment_noise(noise, M - 1, rng)
    T_meas = T_true.copy()
    if np.any(xi_inc):
        inc = np.linalg.inv(T_true[:-1]) @ T_true[1:] @ np.asarray(lie.exp(xi_inc))
        for k in range(1, M):
            T_meas[k] = T_meas[k - 1] @ inc[k - 1]
    xi_pose = np.zeros((M, 6))
    if noise.pose_rot_std or noise.pose_trans_std:
        xi_pose[:, :3] = rng.normal(0, noise.pose_rot_std, (M, 3))
        xi_pose[:, 3:] = rng.normal(0, noise.pose_trans_std, (M, 3))
        T_meas = T_meas @ np.asarray(lie.exp(xi_pose))
    return T_meas, xi_inc, xi_pose


def encoders(q: np.ndarray, noise: Noise, rng: np.random.Generator) -> np.ndarray:
    """The logged joint values: ``q`` with the encoders' noise and quantisation."""
    q_log = q.copy()
    if noise.encoder_std_rad:
        q_log = q_log + rng.normal(0, noise.encoder_std_rad, q_log.shape)
    if noise.encoder_resolution_rad:
        q_log = np.round(q_log / noise.encoder_resolution_rad) * noise.encoder_resolution_rad
    return q_log


def simulate_motion(robot: Robot, motion, noise: Noise = Noise(), seed: int = 1, actual: np.ndarray | None = None,
                    camera_rate_hz: float = 30.0) -> Simulation:
    """Execute a planned motion (:class:`poecal.walking.motion.Motion`) on the actual robot and measure it: the joint
    log is the motion at its own samples (with encoder noise), the camera runs at ``camera_rate_hz`` on the
    motion linearly interpolated between samples (what a joint controller tracking it does); the sole the
    motion names as support is fixed in the world, and through double support the last single-support sole
    stays the reference (the left one before any)."""
    rng = np.random.default_rng(seed)
    actual = robot.actual_parameters() if actual is None else np.asarray(actual, float)
    expansion = robot.model.expansion(robot.joint_names)
    q_motion = expansion.apply(motion.select(expansion.inputs))  # mimic joints follow their leaders
    t_joint = np.asarray(motion.time_s, float)
    t_cam = np.arange(t_joint[0], t_joint[-1] + 1e-12, 1.0 / camera_rate_hz)
    q_cam = np.column_stack([np.interp(t_cam, t_joint, q_motion[:, j]) for j in range(q_motion.shape[1])])
    k = np.clip(np.searchsorted(t_joint, t_cam, side="right") - 1, 0, t_joint.size - 1)
    stance = np.asarray(motion.support)[k]
    ref = stance.copy()
    last = "left"
    for i, s in enumerate(stance):  # double support keeps the last single-support sole
        if s == "double":
            ref[i] = last
        else:
            last = s
    T_meas, T_true, xi_inc, xi_pose = measure(robot, actual, q_cam, ref, noise, rng)
    q_log = encoders(q_motion, noise, rng)
    return Simulation(robot, None, noise, seed, actual, t_joint, q_log, t_cam - noise.clock_offset_s, T_meas,
                      q_cam, T_true, ref, stance, xi_inc, xi_pose)


def _upper_body(robot: Robot, gait: Gait, t: np.ndarray, q_all: np.ndarray) -> None:
    """Torso and head motion: every chain joint that is not a leg joint (waist, neck) oscillates slowly about
    zero, each at its own frequency (0.3 to 0.6 Hz) and phase, within its limits."""
    legs = {j for c in robot.legs.chains.values() for j in c.joint_names}
    names = robot.joint_names
    others = [j for j in names if j not in legs]
    if not others or gait.upper_body_rad <= 0:
        return
    lim = urdf.joint_limits(robot.description, others)
    for k, (j, (lo, hi)) in enumerate(zip(others, lim)):
        room = min(abs(lo) if np.isfinite(lo) else np.inf, abs(hi) if np.isfinite(hi) else np.inf)
        amp = min(gait.upper_body_rad, 0.9 * room)
        freq = 0.3 + 0.3 * ((k * 0.618) % 1.0)
        q_all[:, names.index(j)] = amp * np.sin(2 * np.pi * freq * t + 1.7 * k)


#: The walk's inverse kinematics is solved first at every this many samples, and each sample then starts from
#: the interpolation of those solutions: Newton then needs two or three steps instead of up to thirty.
IK_COARSE_STEP = 16


def ik_walk(chain: Chain, robot: urdf.Description, goals: np.ndarray) -> np.ndarray:
    """The joints (N, n) of ``chain`` reaching the sole poses ``goals`` (N, 4, 4) of a walk (in time order),
    within the joint limits."""
    limits = urdf.joint_limits(robot, chain.joint_names)
    # a bent-knee standing guess: solve the first goal from mid-range, then all from that solution
    mid = np.where(np.isfinite(limits).all(1), limits.mean(1), 0.0)
    q_first = solve_ik(chain, goals[:1], mid, None, iterations=60)
    lim = np.where(np.isfinite(limits), limits, [-np.inf, np.inf])
    n = goals.shape[0]
    if n <= 4 * IK_COARSE_STEP:
        return solve_ik(chain, goals, q_first[0], lim)
    coarse = np.unique(np.r_[np.arange(0, n, IK_COARSE_STEP), n - 1])
    q_coarse = solve_ik(chain, goals[coarse], q_first[0])
    start = np.column_stack([np.interp(np.arange(n), coarse, q_coarse[:, j]) for j in range(chain.n_joints)])
    return solve_ik(chain, goals, start, lim)


# ----------------------------------------------------------------------------------------------------------------
# files


def true_parameter_table(model: Model, actual: np.ndarray) -> dict:
    return {
        "name": np.array(model.param_names),
        "joint": np.repeat(np.array(model.blocks), 6),
        "component": np.array(list(COMPONENTS) * len(model.blocks)),
        "unit": np.array(list(COMPONENT_UNITS) * len(model.blocks)),
        "nominal": model.nominal,
        "actual": np.asarray(actual, float),
    }


def write_joint_csv(path: Path, time_s: np.ndarray, joint_names, q: np.ndarray, signals: dict | None = None) -> None:
    """A joint log as CSV (``time`` + one column per joint, then any ``signals``), every value round-tripping
    exactly."""
    import pyarrow as pa
    import pyarrow.csv as pcsv

    extra = dict(signals or {})
    table = pa.table({"time": np.asarray(time_s, float), **{j: q[:, k] for k, j in enumerate(joint_names)},
                      **{k: np.asarray(v, float) for k, v in extra.items()}})
    with files.atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            header = io.StringIO()
            csv.writer(header, lineterminator="\n").writerow(["time", *joint_names, *extra])
            f.write(header.getvalue().encode())
            pcsv.write_csv(table, f, pcsv.WriteOptions(include_header=False, quoting_style="none"))


def write(sim: Simulation, out: str | os.PathLike, extra: dict | None = None) -> None:
    """Write joints.csv, camera.tum, nominal.urdf, actual.urdf, true_parameters.parquet and meta.json (+ extra)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    robot = sim.robot
    names = robot.joint_names
    write_joint_csv(out / "joints.csv", sim.joint_time_s, names, sim.joint_q, sim.signals)
    for name, columns in sim.tables.items():
        if name.endswith(".csv"):
            write_joint_csv(out / name, columns["time"], [], np.zeros((len(columns["time"]), 0)),
                            {k: v for k, v in columns.items() if k != "time"})
        else:
            files.write_table(out / name, columns)
    what = f"{sim.gait.pattern} walk" if sim.gait is not None else "planned motion"
    data.write_tum(out / "camera.tum", sim.camera_time_s, sim.T_world_camera,
                   header=f"poecal simulate: {what}, seed {sim.seed}, pose of link "
                          f"{robot.spec.camera} in the odometry world frame")
    files.write_text(out / "nominal.urdf", robot.description.text)
    files.write_text(out / "actual.urdf", urdf.export_text(robot.model, sim.actual))
    table = true_parameter_table(robot.model, sim.actual)
    if sim.change is not None:
        files.write_text(out / "changed.urdf", urdf.export_text(robot.model, sim.change[1]))
        table["changed"] = np.asarray(sim.change[1], float)
    files.write_table(out / "true_parameters.parquet", table)
    meta = {
        "engine": sim.engine,
        "physics": sim.physics,
        "robot": {**robot.spec.to_json(), "urdf": "nominal.urdf", "actual_parameters": None},
        "gait": asdict(sim.gait) if sim.gait is not None else None,
        "noise": asdict(sim.noise),
        "seed": sim.seed,
        "change_at_s": sim.change[0] if sim.change is not None else None,
        "joint_rate_hz": sim.joint_rate_hz,
        "camera_rate_hz": sim.camera_rate_hz,
        "joint_range_rad": sim.joint_ranges(),
        "truth": {
            "camera_time_s": sim.camera_time_s.tolist(),
            "joint_names": list(names),
            "q_rad": sim.truth_q.tolist(),
            "reference_foot": sim.reference_foot.tolist(),
            "stance": sim.stance.tolist(),
            "increment_noise_xi": sim.increment_xi.tolist(),
            "pose_noise_xi": sim.pose_xi.tolist(),
        },
    }
    meta.update(extra or {})
    files.write_text(out / "meta.json", json.dumps(meta, indent=1))


# ----------------------------------------------------------------------------------------------------------------
# a tracker's postures (fixed-base calibration; known truth)


@dataclass(frozen=True, eq=False)
class TrackerSimulation:
    """Postures of a fixed-base chain and what a tracker measured of a marker on its tool, with the truth."""

    q: np.ndarray  # (N, n) joint readings (what the robot reports)
    points: np.ndarray | None  # (N, M, 3) measured marker points in the tracker frame
    poses: np.ndarray | None  # (N, 4, 4) measured marker body poses in the tracker frame
    actual: np.ndarray  # the chain's actual parameters
    X: np.ndarray  # tracker frame in the base
    markers: np.ndarray | None  # (M, 3) in the tool
    Y: np.ndarray | None  # marker body in the tool
    outlier_rows: np.ndarray  # postures with a gross error


def random_postures(chain: Chain, limits: np.ndarray, n: int, seed: int, margin: float = 0.1) -> np.ndarray:
    """(n, joints) uniform within the joint limits shrunk by ``margin`` of their range (unbounded: +-pi/2)."""
    lim = np.where(np.isfinite(limits), limits, [-np.pi / 2, np.pi / 2])
    lo = lim[:, 0] + margin * (lim[:, 1] - lim[:, 0])
    hi = lim[:, 1] - margin * (lim[:, 1] - lim[:, 0])
    return np.random.default_rng(seed).uniform(lo, hi, (n, chain.n_joints))


def simulate_tracker(model: Model, q: np.ndarray, actual: np.ndarray, X: np.ndarray, markers: np.ndarray | None = None,
                     Y: np.ndarray | None = None, sigma_m: float = 0.0, sigma_rad: float = 0.0,
                     outlier_fraction: float = 0.0, outlier_m: float = 0.02, seed: int = 0,
                     compliance: dict | None = None, torque: np.ndarray | None = None) -> TrackerSimulation:
    """Measure ``markers`` (points in the tool) or the body ``Y`` at postures ``q`` through the actual chain
    (``q + c * tau`` for the compliant joints) and the tracker frame ``X``: Gaussian noise of ``sigma_m`` per
    coordinate (``sigma_rad`` per rotation component, poses, in the body frame), and on ``outlier_fraction``
    of the postures a gross error of ``outlier_m`` (a shift of the measured body)."""
    rng = np.random.default_rng(seed)
    chain = model.chains["arm"]
    q_true = np.array(q, float)
    for j, c in (compliance or {}).items():
        k = chain.joint_names.index(j)
        q_true[:, k] += c * torque[:, k]
    T = np.linalg.inv(X) @ chain.fk(q_true, actual).reshape(-1, 4, 4)
    N = T.shape[0]
    bad = rng.permutation(N)[: int(round(outlier_fraction * N))]
    shift = np.zeros((N, 3))
    if bad.size:
        d = rng.normal(size=(bad.size, 3))
        shift[bad] = outlier_m * d / np.linalg.norm(d, axis=1, keepdims=True)
    if markers is not None:
        P = np.einsum("nij,mj->nmi", T[:, :3, :3], markers) + T[:, None, :3, 3]
        P = P + rng.normal(0.0, sigma_m, P.shape) + shift[:, None, :]
        return TrackerSimulation(np.asarray(q, float), P, None, actual, X, markers, None, np.sort(bad))
    M = T @ Y
    xi = np.c_[rng.normal(0.0, sigma_rad, (N, 3)), rng.normal(0.0, sigma_m, (N, 3))]
    M = np.array([m @ np.asarray(lie.exp(x)) for m, x in zip(M, xi)])
    M[:, :3, 3] += shift
    return TrackerSimulation(np.asarray(q, float), None, M, actual, X, None, Y, np.sort(bad))
