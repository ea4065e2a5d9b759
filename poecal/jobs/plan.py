"""The ``poecal plan`` job: a motion the robot executes on its own feet so that its head camera's odometry
determines what walking cannot.

What moves the information is the support leg's configuration relative to the camera: during single support
the sole is still, and every joint of the chain sole -> pelvis -> camera can sweep its range. The plan stands on
two fixed footprints, a few long stances alternating the support foot (a stance change costs a transfer and
two lifts, time the support chains cannot see):

- double support, **transfer**: the pelvis moves (minimum jerk) from above one sole to above the other, both
  legs by inverse kinematics, both soles flat;
- single support, **lift** / **lower**: the swing sole rises vertically by ``lift_m`` and comes back down;
- single support, **excite**: a chain of phases from the lifted posture through postures drawn from the whole
  feasible set and back, each ``q(t) = m(t) + sum_k phi_k(t/T) c_k`` with ``m`` the minimum-jerk move from the
  phase's start to its destination and ``phi_k(s) = 64 s^3 (1 - s)^3 cos(k pi s)`` (C2: at rest at both ends)
  over the support leg, the swing leg and any upper-body joint of the chains. A phase's destination is the one
  of ``candidates`` random feasible postures (:func:`posture_pool`) whose move alone lowers the criterion most
  (:func:`next_posture`): what a walk's neighbourhood cannot show, postures far apart can. Its coefficients
  ``c`` are chosen by IPOPT (CasADi) to minimise the A-optimal criterion of :mod:`poecal.design`, the
  predicted RMS position error on random leg configurations after all the phases so far (sequential design:
  each phase adds what the previous ones left undetermined; a phase is judged by the part of the criterion its
  own support chain can lower, not by the other leg's), then re-optimised knowing all the other phases
  (``refine_passes``), under the constraints of
  :func:`poecal.motion.check` at dense samples: joint limits with a margin, joint speeds and accelerations,
  the zero-moment point of the point-mass model over the support sole (so that the motion's own
  accelerations do not tip the robot), the swing sole above the ground with a clearance, the pelvis height
  difference of paper eq. 1 above its threshold (so that ``poecal calibrate`` detects the support without
  contact signals), the swing foot beside the support foot, and the centre of mass over the support sole with
  a margin (quasi-static balance; the pelvis where the URDF has no inertials).

``plan.json`` says what the plan is predicted to determine against a plain walk of the same duration (both run
through the calibration's own pipeline: support detection, pairs), with the criterion used.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import casadi as cs
import numpy as np
from scipy import sparse

from .. import files
from .. import simulate as sim_mod
from ..errors import InputError, SolveError
from ..estimation import design, evaluate, identify, residual
from ..geometry import batch, inertia, lie
from ..geometry.robot import Robot, RobotSpec
from ..options import DEFAULT_EPSILON_M
from ..outputs import results
from ..walking import motion as motion_mod
from ..walking.motion import Feet, Motion
from .calibrate import prepare_logs

MOTION = "motion.csv"
PLAN_JSON = "plan.json"

#: The paper's increment noise (uniform +-0.1 mrad, +-0.2 mm) as per-component std: the design's noise.
PAPER_NOISE = (1e-4 / np.sqrt(3), 2e-4 / np.sqrt(3))
#: The design prior: uniform +-5 mm / +-10 mrad deviations, as std.
DESIGN_PRIOR = (5e-3 / np.sqrt(3), 1e-2 / np.sqrt(3))
#: The nonlinear excite constraints (balance, clearance) hold at samples; their margins are widened by this factor
#: so that they also hold between samples (the checks measure the written motion at its own rate against the
#: options' margins); a phase whose joint values, speeds or accelerations break a bound between its samples is
#: planned again with theirs widened too.
SAMPLED_MARGIN = 1.25
#: The shortest excitation phase a plan schedules (s).
MIN_EXCITE_S = 2.0


#: The longest motion one plan makes [s]: a 600 s plan takes over an hour to design on a laptop core.
MAX_PLAN_S = 600.0
#: The rates a plan samples at most [Hz] (motion.csv, the camera).
MAX_RATE_HZ = 1000.0
MAX_DESIGN_RATE_HZ = 100.0
#: A transfer or lift slowed beyond this (or the plan's duration) means speed bounds in the wrong unit.
MAX_SEGMENT_S = 60.0
#: A limit margin this large leaves no range on common joints (a knee's range is about 2.5 rad).
MAX_LIMIT_MARGIN_RAD = 0.5


@dataclass(frozen=True)
class PlanOptions:
    duration_s: float = 60.0
    rate_hz: float = 100.0  # motion.csv
    camera_rate_hz: float = 30.0  # the odometry the design assumes
    design_rate_hz: float = 10.0  # the pairs of the optimiser's objective (the design adds the camera's own)
    excite_s: float = 6.0  # about; the phases fill each stance
    stance_s: float = 30.0  # about: how long the robot stands on one foot (with its transfer and lifts)
    transfer_s: float = 1.2
    lift_s: float = 0.6
    lift_m: float | None = None  # default: the support threshold + 3 cm
    velocity_rad_s: float = 1.0
    acceleration_rad_s2: float = 4.0
    limit_margin_rad: float = 0.05
    clearance_m: float = 0.02
    epsilon_m: float = DEFAULT_EPSILON_M  # the support detection the motion must satisfy (paper eq. 1)
    feet: Feet = field(default_factory=Feet)
    crouch: float = 0.92  # pelvis height over the soles, as a share of the straight-leg height
    bases: int = 5
    samples_per_s: float = 12.0  # constraint samples (sampled_rate_margin and SAMPLED_MARGIN cover between them)
    noise: tuple[float, float] = PAPER_NOISE  # rad, m per residual component
    prior: tuple[float, float] = DESIGN_PRIOR  # m, rad
    max_iterations: int = 150
    refine_passes: int = 1  # after the sequential design: passes re-optimising each phase knowing all the others
    candidates: int = 40  # postures tried for each excitation phase's destination
    pool: int = 1000  # feasible postures drawn per foot
    walk_weight: float = 1.0  # the criterion: random configurations, plus this much of walking (both vs nominal)
    seed: int = 0

    def __post_init__(self):
        for name in ("duration_s", "rate_hz", "camera_rate_hz", "design_rate_hz", "excite_s", "stance_s", "transfer_s",
                     "lift_s", "velocity_rad_s", "acceleration_rad_s2"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise InputError(f"plan option {name} is {v!r}; give a positive number")
        if isinstance(self.refine_passes, bool) or not (isinstance(self.refine_passes, int)
                                                          and self.refine_passes >= 0):
            raise InputError(f"plan option refine_passes is {self.refine_passes!r}; give 0 or more passes")
        if self.rate_hz < 100:
            raise InputError(f"plan option rate_hz is {self.rate_hz:g}; a motion is written at 100 Hz or more")
        # what the machine can do, checked before any work (the planner's time grows with the duration, its
        # samples with the rates)
        for name, top, why in (("duration_s", MAX_PLAN_S, "plan several shorter motions and walk them in turn"),
                               ("rate_hz", MAX_RATE_HZ, "a motion is executed at a servo rate of at most 1 kHz"),
                               ("camera_rate_hz", MAX_RATE_HZ, "the odometry the design assumes"),
                               ("design_rate_hz", MAX_DESIGN_RATE_HZ, "the objective's pairs; the camera's own "
                                                                      "pairs are added")):
            if getattr(self, name) > top:
                raise InputError(f"plan option {name} is {getattr(self, name):g}; at most {top:g} ({why})")
        if not (0 <= self.limit_margin_rad < MAX_LIMIT_MARGIN_RAD):
            raise InputError(f"plan option limit_margin_rad is {self.limit_margin_rad:g} rad; give a margin from 0 "
                             f"to {MAX_LIMIT_MARGIN_RAD:g} rad inside each joint limit")

    @property
    def lift(self) -> float:
        return self.lift_m if self.lift_m is not None else self.epsilon_m + 0.03


# ----------------------------------------------------------------------------------------------------------------
# basis functions of an excite phase


def basis(s: np.ndarray, k_max: int, derivative: int = 0) -> np.ndarray:
    """(len(s), k_max) ``phi_k(s) = w(s) cos(k pi s)``, ``w = 64 s^3 (1 - s)^3``, or its first / second
    derivative in s: zero with two derivatives at s = 0 and 1.

    >>> float(basis(np.array([0.5]), 1)[0, 0])
    1.0
    >>> float(np.abs(basis(np.array([0.0, 1.0]), 3, derivative=2)).max())
    0.0
    """
    s = np.asarray(s, float)[:, None]
    k = np.arange(k_max)[None, :] * np.pi
    w = 64 * s**3 * (1 - s) ** 3
    c, sn = np.cos(k * s), np.sin(k * s)
    if derivative == 0:
        return w * c
    w1 = 192 * s**2 * (1 - s) ** 2 * (1 - 2 * s)
    if derivative == 1:
        return w1 * c - w * k * sn
    w2 = 384 * s * (1 - s) * ((1 - 2 * s) ** 2 - s * (1 - s))
    return w2 * c - 2 * w1 * k * sn - w * k**2 * c


def minimum_jerk(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


# ----------------------------------------------------------------------------------------------------------------
# postures on two footprints


@dataclass(frozen=True, eq=False)
class Stance:
    """The postures of one support side: weight over its sole with both feet down (``down``) and with the
    swing sole lifted (``up``), as full joint vectors in ``Robot.joint_names`` order."""

    side: str
    down: np.ndarray
    up: np.ndarray
    T_world_pelvis: np.ndarray


def _footprints(robot: Robot) -> tuple[dict, float, float]:
    legs = robot.legs.chains
    T0 = {s: legs[s].fk(np.zeros(legs[s].n_joints)) for s in ("left", "right")}
    height = float(-(T0["left"][2, 3] + T0["right"][2, 3]) / 2)
    spacing = float(T0["left"][1, 3] - T0["right"][1, 3])
    if not spacing > 0:
        raise InputError(f"{robot.spec.urdf}: the left sole is not left of the right one at the zero posture; check "
                         "the foot links")
    out = {}
    for s, sign in (("left", 1.0), ("right", -1.0)):
        T = np.eye(4)
        T[1, 3] = sign * spacing / 2
        out[s] = T
    return out, height, spacing


def _full(robot: Robot, parts: dict[str, np.ndarray]) -> np.ndarray:
    """A joint vector in ``robot.joint_names`` order from {chain side: its joint values} (legs chains)."""
    names = robot.joint_names
    q = np.zeros(len(names))
    for side, values in parts.items():
        for j, v in zip(robot.legs.chains[side].joint_names, values):
            q[names.index(j)] = v
    return q


def _ik_legs(robot: Robot, T_world_pelvis: np.ndarray, soles: dict[str, np.ndarray], q0: dict) -> dict:
    """Both legs' joints (N, 6 each) for pelvis poses (N, 4, 4) and sole poses {side: (N, 4, 4)}."""
    out = {}
    inv_p = np.linalg.inv(T_world_pelvis)
    for side, T_sole in soles.items():
        chain = robot.legs.chains[side]
        lim = robot.limits(chain.joint_names)
        lim = np.where(np.isfinite(lim), lim, [-np.inf, np.inf])
        out[side] = sim_mod.solve_ik(chain, inv_p @ T_sole, q0[side], lim, iterations=60)
    return out


def _com_world(robot: Robot, q: np.ndarray, base_side: str, T_world_base: np.ndarray) -> np.ndarray:
    m = Motion(np.zeros(1), robot.joint_names, q[None], np.array(["double"]))
    base = robot.spec.left_foot if base_side == "left" else robot.spec.right_foot
    c = motion_mod.centre_of_mass(robot, m, base)[0]
    return T_world_base[:3, :3] @ c + T_world_base[:3, 3]


def stance_postures(robot: Robot, options: PlanOptions) -> tuple[dict[str, Stance], np.ndarray, dict]:
    """The two stances and the neutral standing posture (weight between the feet), and the footprints."""
    feet, leg_height, _ = _footprints(robot)
    h = options.crouch * leg_height
    legs = robot.legs.chains
    mid = {s: np.where(np.isfinite(robot.limits(legs[s].joint_names)).all(1),
                       robot.limits(legs[s].joint_names).mean(1), 0.0) for s in ("left", "right")}
    T_p = np.eye(4)
    T_p[2, 3] = h
    q_n = _ik_legs(robot, T_p[None], {s: feet[s][None] for s in feet}, mid)
    neutral = _full(robot, {s: q_n[s][0] for s in q_n})
    stances = {}
    for side, other in (("left", "right"), ("right", "left")):
        T_p = np.eye(4)
        T_p[:3, 3] = [0.0, feet[side][1, 3], h]
        lifted = feet[other].copy()
        lifted[2, 3] = options.lift
        q0 = {s: q_n[s][0] for s in q_n}
        for _ in range(8):  # the pelvis moved until the centre of mass is over the support sole
            qu = _ik_legs(robot, T_p[None], {side: feet[side][None], other: lifted[None]}, q0)
            up = _full(robot, {s: qu[s][0] for s in qu})
            com = _com_world(robot, up, side, feet[side])
            err = com[:2] - feet[side][:2, 3]
            if np.abs(err).max() < 1e-5:
                break
            T_p[:2, 3] -= err
            q0 = {s: qu[s][0] for s in qu}
        qd = _ik_legs(robot, T_p[None], {side: feet[side][None], other: feet[other][None]}, q0)
        down = _full(robot, {s: qd[s][0] for s in qd})
        stances[side] = Stance(side, down, up, T_p.copy())
    return stances, neutral, feet


# ----------------------------------------------------------------------------------------------------------------
# the phases


def _times(duration_s: float, rate_hz: float) -> np.ndarray:
    n = max(2, int(round(duration_s * rate_hz)))
    return np.arange(n) / rate_hz


def transfer(robot: Robot, feet: dict, q_from: np.ndarray, q_to: np.ndarray, T_from: np.ndarray,
             T_to: np.ndarray, duration_s: float, rate_hz: float) -> np.ndarray:
    """Double support: the pelvis from ``T_from`` to ``T_to`` (minimum jerk), both soles on their footprints."""
    t = _times(duration_s, rate_hz)
    a = minimum_jerk(t / duration_s)
    T_p = np.tile(T_from, (t.size, 1, 1))
    xi = np.asarray(lie.log(np.linalg.inv(T_from) @ T_to)).reshape(6)
    T_p = T_p @ np.asarray([np.asarray(lie.exp(ak * xi)) for ak in a])
    names = robot.joint_names
    q0 = {s: np.array([q_from[names.index(j)] for j in robot.legs.chains[s].joint_names]) for s in feet}
    qs = _ik_legs(robot, T_p, {s: np.tile(feet[s], (t.size, 1, 1)) for s in feet}, q0)
    q = np.tile(q_from, (t.size, 1))
    for s in feet:
        for k, j in enumerate(robot.legs.chains[s].joint_names):
            q[:, names.index(j)] = qs[s][:, k]
    return q


def lift(robot: Robot, feet: dict, stance: Stance, options: PlanOptions, down: bool = False) -> np.ndarray:
    """Single support: the swing sole straight up by ``lift_m`` (or down), the support leg still."""
    t = _times(options.lift_s, options.rate_hz)
    a = minimum_jerk(t / options.lift_s)
    if down:
        a = 1 - a
    other = "right" if stance.side == "left" else "left"
    T_sole = np.tile(feet[other], (t.size, 1, 1))
    T_sole[:, 2, 3] += a * options.lift
    names = robot.joint_names
    chain = robot.legs.chains[other]
    q0 = {other: np.array([stance.down[names.index(j)] for j in chain.joint_names])}
    qs = _ik_legs(robot, np.tile(stance.T_world_pelvis, (t.size, 1, 1)), {other: T_sole}, q0)
    q = np.tile(stance.down, (t.size, 1))
    for k, j in enumerate(chain.joint_names):
        q[:, names.index(j)] = qs[other][:, k]
    return q


def speed_bounds(robot: Robot, names, options: PlanOptions) -> np.ndarray:
    """Per joint of ``names``: the plan's speed bound ``velocity_rad_s``, or the URDF's ``<limit velocity>``
    where that is lower (a plan never asks a joint for more than its URDF declares)."""
    v = robot.velocity_limits(names)
    return np.where(np.isfinite(v), np.minimum(v, options.velocity_rad_s), options.velocity_rad_s)


def speed(q: np.ndarray, rate_hz: float) -> tuple[float, float]:
    """The largest joint speed and acceleration of a trajectory sampled at ``rate_hz`` (finite differences)."""
    v = np.diff(q, axis=0) * rate_hz
    a = np.diff(v, axis=0) * rate_hz
    return float(np.abs(v).max(initial=0.0)), float(np.abs(a).max(initial=0.0))


def slowed(robot: Robot, segment: Callable[[float], np.ndarray], duration_s: float, support: str,
           options: PlanOptions) -> float:
    """The shortest duration from ``duration_s`` up at which the minimum-jerk ``segment(T)`` (its joint
    trajectory over T seconds, on ``support``) keeps the speed and acceleration bounds and its zero-moment point
    inside the support polygon by the balance margin (speed scales with 1/T, acceleration and the ZMP's offset
    from the centre of mass with 1/T^2)."""
    T = duration_s
    for _ in range(20):
        q = segment(T)
        m = Motion(np.arange(q.shape[0]) / options.rate_hz, robot.joint_names, q, np.full(q.shape[0], support))
        c = motion_mod.check(robot, m, options.feet)
        v_share = np.abs(np.diff(q, axis=0)).max(axis=0) * options.rate_hz / speed_bounds(robot, robot.joint_names,
                                                                                           options)
        factor = max(1.0, float(v_share.max()), np.sqrt(c["acceleration_max"] / options.acceleration_rad_s2))
        if c["zmp_margin_min_m"] < options.feet.com_margin_m:
            factor = max(factor, 1.1)
        if factor == 1.0:
            return T
        T = float(np.ceil(T * factor * 1.02 * 10) / 10)
        if T > max(options.duration_s, MAX_SEGMENT_S):  # before segment(T) samples it: at 1e-6 rad/s, gigabytes
            slow = np.argmax(v_share)
            raise InputError(f"the {support} support's {'transfer' if support == 'double' else 'lift'} needs "
                             f"{T:.3g} s or more at the speed bounds ({robot.joint_names[slow]} "
                             f"{speed_bounds(robot, robot.joint_names, options)[slow]:g} rad/s, the lower of "
                             f"--velocity and the URDF's <limit velocity>), longer than "
                             f"{max(options.duration_s, MAX_SEGMENT_S):g} s: check the URDF's velocity limits (rad/s) "
                             "and --velocity")
    raise SolveError(f"no duration keeps the {support} support's transfer within the balance margin "
                     f"({options.feet.com_margin_m} m): check the sole size (--sole) and the feet links")


@dataclass
class Design:
    """What the sequential design accumulates: the information so far and the criterion's pieces."""

    S: np.ndarray  # random-configuration sensitivity
    prior_var: np.ndarray
    w: np.ndarray  # whitening per residual component
    F: np.ndarray  # information so far
    S_walk: np.ndarray | None = None  # a walk's sensitivity
    walk_weight: float = 0.0

    def error_m(self) -> float:
        return design.predicted_error(self.S, self.F, self.prior_var)

    def walk_error_m(self) -> float:
        return design.predicted_error(self.S_walk, self.F, self.prior_var) if self.S_walk is not None else np.nan

    def criterion(self) -> float:
        """``tr(A (F + D^-1)^-1)`` (:meth:`weighting`): what the design minimises."""
        return float(np.trace(self.weighting() @ np.linalg.inv(self.F + np.diag(1.0 / self.prior_var))))

    def weighting(self) -> np.ndarray:
        """The criterion's matrix ``A``: ``tr(A C)`` is the squared random-configuration error relative to the
        nominal model's, plus ``walk_weight`` times the same on walking."""
        zero = np.zeros_like(self.F)
        A = self.S / design.predicted_error(self.S, zero, self.prior_var) ** 2
        if self.S_walk is not None and self.walk_weight > 0:
            A = A + self.walk_weight * self.S_walk / design.predicted_error(self.S_walk, zero, self.prior_var) ** 2
        return A

    def add(self, robot: Robot, q: np.ndarray, side: str, rate_hz: float, camera_rate_hz: float) -> None:
        """The information of a single-support segment, sampled at the camera's rate."""
        chain = robot.model.chains[side]
        step = max(1, int(round(rate_hz / camera_rate_hz)))
        qc = q[::step][:, [robot.joint_names.index(j) for j in chain.joint_names]]
        if qc.shape[0] >= 2:
            self.F = self.F + design.information(chain, qc[:-1], qc[1:], self.w)


def walk_sensitivity(robot: Robot, seed: int = 0, n: int = 300) -> np.ndarray:
    """The sensitivity (:func:`poecal.design.sensitivity`) of a nominal 15 s circle walk's frame pairs within
    its single-support phases (``n`` per foot): what the held-out walk error measures."""
    sim = sim_mod.simulate(robot, sim_mod.Gait(), sim_mod.Noise(), seed=seed + 1, actual=robot.model.nominal)
    rng = np.random.default_rng(seed)
    pairs = {}
    for foot, chain in robot.model.chains.items():
        idx = evaluate.within_phase_pairs(sim.stance, sim.camera_time_s, foot)
        idx = idx[rng.choice(len(idx), min(n, len(idx)), replace=False)]
        q = sim.truth_q[:, [robot.joint_names.index(j) for j in chain.joint_names]]
        pairs[foot] = (q[idx[:, 0]], q[idx[:, 1]])
    return design.sensitivity(robot.model, pairs)


@dataclass(frozen=True, eq=False)
class Constraints:
    """The nonlinear constraints of single support on one side, over the full joint vector ``q``
    (``Robot.joint_names`` order), with their bounds and their Jacobians in ``q`` (and ``q'``, ``q''``), so that an
    excitation phase's Jacobian in its coefficients is a product with the basis (:func:`excite`)."""

    static: cs.Function  # q -> g (paper eq. 1, the swing sole's corners and side, the centre of mass)
    lo: np.ndarray
    hi: np.ndarray
    zmp: cs.Function  # q, q', q'' -> the zero-moment point (x, y) in the support sole's frame
    zmp_lo: np.ndarray
    zmp_hi: np.ndarray
    static_jac: cs.Function  # q -> dg/dq
    zmp_jac: cs.Function  # q, q', q'' -> dz/dq, dz/dq', dz/dq''


def constraint_functions(robot: Robot, side: str, options: PlanOptions) -> Constraints:
    """Symbolic constraints of a posture in single support on ``side`` (:class:`Constraints`)."""
    names = robot.joint_names
    other = "right" if side == "left" else "left"
    q = cs.SX.sym("q", len(names))
    sup = robot.support.chains

    def part(chain):
        return cs.vertcat(*[q[names.index(j)] for j in chain.joint_names])

    T_s = sup[side].fk_sym(part(sup[side]), cs.DM(sup[side].nominal))  # support sole -> pelvis
    T_o = sup[other].fk_sym(part(sup[other]), cs.DM(sup[other].nominal))  # swing sole -> pelvis
    T_so = T_s @ lie.inverse(T_o)  # swing sole in the support sole's frame
    g, lo, hi = [], [], []
    # eq. 1: the support detected with a 2 cm margin
    g.append(T_s[2, 3] - T_o[2, 3])
    lo.append(options.epsilon_m + 0.02)
    hi.append(np.inf)
    for c in options.feet.corners():  # the swing sole's corners above the ground
        g.append((T_so @ cs.DM(np.r_[c, 1.0]))[2])
        lo.append(options.clearance_m)
        hi.append(np.inf)
    _, _, spacing = _footprints(robot)
    sign = -1.0 if side == "left" else 1.0  # the swing foot stays on its own side
    g.append(sign * T_so[1, 3])
    lo.append(0.6 * spacing)
    hi.append(np.inf)
    # the centre of mass over the support sole
    desc = robot.description
    base = robot.spec.left_foot if side == "left" else robot.spec.right_foot
    if motion_mod.has_inertials(desc):
        com = inertia.centre_of_mass_function(desc, base, tuple(names), tuple(sorted(robot.spec.freeze.items())))(q)
    else:
        com = T_s[0:3, 3]
    f = options.feet
    m = SAMPLED_MARGIN * f.com_margin_m
    g += [com[0], com[1]]
    lo += [-f.length_m / 2 + m, -f.width_m / 2 + m]
    hi += [f.length_m / 2 - m, f.width_m / 2 - m]
    g = cs.vertcat(*g)
    static = cs.Function(f"plan_constraints_{side}", [q], [g])
    # the zero-moment point of the point-mass model, z = c_xy - c_z c''_xy / (g + c''_z), over the sole:
    # c'' = J_c q'' + (dJ_c/dt) q', as directional derivatives (forward mode: a few evaluations of c, not n)
    qd, qdd = cs.SX.sym("qd", len(names)), cs.SX.sym("qdd", len(names))
    c_vel = cs.jtimes(com, q, qd)
    c_acc = cs.jtimes(com, q, qdd) + cs.jtimes(c_vel, q, qd)
    zmp = com[0:2] - com[2] * c_acc[0:2] / (motion_mod.GRAVITY_M_S2 + c_acc[2])
    return Constraints(
        static, np.array(lo), np.array(hi), cs.Function(f"plan_zmp_{side}", [q, qd, qdd], [zmp]),
        np.array([-f.length_m / 2 + m, -f.width_m / 2 + m]), np.array([f.length_m / 2 - m, f.width_m / 2 - m]),
        cs.Function(f"plan_constraints_jac_{side}", [q], [cs.jacobian(g, q)]),
        cs.Function(f"plan_zmp_jac_{side}", [q, qd, qdd], [cs.jacobian(zmp, v) for v in (q, qd, qdd)]))


def seen_by(chain, limits: np.ndarray, n: int = 40, seed: int = 0) -> np.ndarray:
    """(P,) True for the parameters the relative poses of ``chain`` depend on (in ``n`` random pairs of
    configurations within ``limits``, unbounded joints +-pi)."""
    rng = np.random.default_rng(seed)
    lim = np.where(np.isfinite(limits), limits, [-np.pi, np.pi])
    qa, qb = (rng.uniform(lim[:, 0], lim[:, 1], (n, chain.n_joints)) for _ in range(2))
    d = np.diag(design.information(chain, qa, qb, np.ones(6)))
    return d > 1e-12 * d.max()  # (the first link's parameters cancel to rounding)


def sampled_rate_margin(duration_s: float, spacing_s: float, bases: int) -> float:
    """The factor by which an excitation phase's speed and acceleration bounds are divided at its samples. A
    signal of angular frequency w at most whose samples ``spacing_s`` = h apart keep a bound keeps it everywhere
    within a share (w h)^2 / 8 of it (at its maximum the first derivative vanishes, the second is at most w^2
    times the signal); a phase's top frequency is the basis's (``bases`` - 1) pi / T plus about its window's
    2 pi / T, and the share is taken 1.5 times.

    >>> round(sampled_rate_margin(6.45, 6.45 / 77, 5), 4)  # a 60 s plan's phases at 12 samples per second
    1.0112
    >>> round(sampled_rate_margin(3.0, 3.0 / 36, 5), 4)  # short phases are faster
    1.0514
    """
    w = (bases + 1) * np.pi / duration_s
    return float(1.0 + 1.5 * (w * spacing_s) ** 2 / 8)


def phase_variables(robot: Robot, side: str) -> list[str]:
    """The joints an excitation phase on ``side`` moves: the support chain's (to the camera) and the swing leg's."""
    other = "right" if side == "left" else "left"
    return list(dict.fromkeys(list(robot.model.chains[side].joint_names) +
                              list(robot.legs.chains[other].joint_names)))


def phase_constraints(robot: Robot, side: str, options: PlanOptions, constraints: Constraints, q_from: np.ndarray,
                      q_to: np.ndarray, wide: bool = False, chain_rule: bool = True
                      ) -> tuple[cs.Function, np.ndarray, np.ndarray]:
    """The constraints of an excitation phase of ``excite_s`` from ``q_from`` to ``q_to`` on ``side`` as a function
    of its coefficients ``vec(C)`` (:func:`excite`; ``C`` is (``bases``, :func:`phase_variables`)), with their
    lower and upper bounds: the joint values, speeds and accelerations (linear in ``C``) and the
    :class:`Constraints` (nonlinear) at ``samples_per_s``. The nonlinear part's Jacobian is the chain rule of
    its samples' Jacobians (``chain_rule=False``: CasADi's own AD, the reference of tests and benchmarks)."""
    names = robot.joint_names
    var = phase_variables(robot, side)
    iv = [names.index(j) for j in var]
    K, nv, T = options.bases, len(var), options.excite_s
    xs = cs.MX.sym("x", K * nv)  # vec(C), column-major: joint by joint
    # the linear constraints (joint values, speeds, accelerations) at the samples: between samples h apart a
    # value exceeds its largest sample by at most h^2/8 times its second derivative's bound, so the joint values
    # keep ``limit_margin_rad`` plus that (the accelerations are bounded), and the speeds and accelerations lose
    # only :func:`sampled_rate_margin` of their bounds; :func:`linear_excess` checks the written motion, and a
    # phase that breaks a bound anyway is planned again with the margins widened by SAMPLED_MARGIN
    lim = robot.limits(var)
    M = max(8, int(round(T * options.samples_per_s)))
    s = (np.arange(M) + 0.5) / M
    h = T / M
    margin = SAMPLED_MARGIN * options.limit_margin_rad if wide else \
        options.limit_margin_rad + options.acceleration_rad_s2 * h**2 / 8
    lo_q = np.where(np.isfinite(lim[:, 0]), lim[:, 0] + margin, -1e3)
    hi_q = np.where(np.isfinite(lim[:, 1]), lim[:, 1] - margin, 1e3)
    bases = [basis(s, K, d) / T**d for d in range(3)]
    path = minimum_jerk_move(q_from, q_to, T, s * T)
    rate_margin = SAMPLED_MARGIN if wide else sampled_rate_margin(T, h, K)
    J_lin, off, lbg, ubg = [], [], [], []
    for d, bound in ((0, None), (1, speed_bounds(robot, var, options) / rate_margin),
                     (2, np.full(nv, options.acceleration_rad_s2 / rate_margin))):
        J_lin.append(np.kron(np.eye(nv), bases[d]))  # rows joint by joint, then sample
        off.append(path[d][:, iv].T.ravel())
        lbg.append(np.repeat(lo_q, M) if bound is None else np.repeat(-bound, M))
        ubg.append(np.repeat(hi_q, M) if bound is None else np.repeat(bound, M))
    g_lin = cs.DM(sparse.csc_matrix(np.vstack(J_lin))) @ xs + cs.DM(np.concatenate(off))
    # the nonlinear constraints at the same samples (their margins widened by SAMPLED_MARGIN), with their
    # Jacobian by the chain rule: each sample's Jacobian in (q, q', q'') times the basis there (CasADi's own AD
    # would sweep every coefficient through every sample)
    Cm = cs.reshape(xs, K, nv)
    full = [cs.MX(cs.DM(x)) for x in path]
    for Q_d, B in zip(full, bases):  # the phase's joint values, speeds, accelerations at the samples
        Qv = Q_d[:, iv] + cs.DM(B) @ Cm
        for k, col in enumerate(iv):
            Q_d[:, col] = Qv[:, k]
    args = [Q_d.T for Q_d in full]
    g_nl = cs.vertcat(cs.vec(constraints.static.map(M)(args[0])), cs.vec(constraints.zmp.map(M)(*args)))
    J_static = constraints.static_jac.map(M)(args[0])  # (rows, n M): sample by sample
    J_zmp = constraints.zmp_jac.map(M)(*args)
    n = len(names)
    cols = np.add.outer(np.arange(M) * n, iv).ravel()  # each sample's chain and swing joints

    def by_sample(Js):  # [(rows, n M) per input] -> (M rows, K nv): sample i's rows J_i[:, iv] kron basis_i
        blocks = [sum(cs.mtimes(J[:, cols[i * nv:(i + 1) * nv]], cs.DM(np.kron(np.eye(nv), B[i:i + 1])))
                      for J, B in zip(Js, bases)) for i in range(M)]
        return cs.vertcat(*blocks)

    jac_nl = cs.vertcat(by_sample([J_static]), by_sample(list(J_zmp)))
    out = cs.MX.sym("out", g_nl.sparsity())
    f_nl = cs.Function("plan_excite_nl", [xs], [g_nl],
                       {"custom_jacobian": cs.Function("jac_plan_excite_nl", [xs, out], [jac_nl]),
                        "jac_penalty": 0, "never_inline": True} if chain_rule else {})
    lbg += [np.tile(constraints.lo, M), np.tile(constraints.zmp_lo, M)]
    ubg += [np.tile(constraints.hi, M), np.tile(constraints.zmp_hi, M)]
    return (cs.Function("plan_excite_g", [xs], [cs.vertcat(g_lin, f_nl(xs))]), np.concatenate(lbg),
            np.concatenate(ubg))


def excite(robot: Robot, stance: Stance, dsg: Design, options: PlanOptions, rng: np.random.Generator,
           constraints: Constraints, q_from: np.ndarray | None = None, q_to: np.ndarray | None = None,
           start: np.ndarray | None = None, wide: bool = False) -> tuple[np.ndarray, dict]:
    """The excite phase from ``q_from`` to ``q_to`` (both at rest; default ``stance.up``): the minimum-jerk move
    between them plus the Fourier terms IPOPT chooses (from ``start``, an earlier phase's ``coefficients``, if
    given); its joint trajectory at ``rate_hz`` and IPOPT's report, with the ``coefficients`` (an array) and the
    ``margins`` its linear constraints kept (``fine``; ``wide`` when the fine ones broke a bound between samples,
    :func:`phase_constraints`)."""
    q_from = stance.up if q_from is None else q_from
    q_to = stance.up if q_to is None else q_to
    names = robot.joint_names
    side = stance.side
    var = phase_variables(robot, side)
    iv = [names.index(j) for j in var]
    K, nv, T = options.bases, len(var), options.excite_s
    C = cs.MX.sym("C", K, nv)
    # objective: the information of the camera-rate pairs of this phase added to what came before
    # the objective's pairs at the design rate: for increment noise a pair's information grows with the square
    # of its step, so the camera-rate information is that of the design-rate pairs times design/camera rate
    rate = min(options.design_rate_hz, options.camera_rate_hz)
    n_cam = max(2, int(round(T * rate)))
    s_cam = np.linspace(0.0, 1.0, n_cam + 1)
    base = minimum_jerk_move(q_from, q_to, T, s_cam * T)[0]
    Q = cs.MX(cs.DM(base))
    Qv = cs.DM(base[:, iv]) + cs.DM(basis(s_cam, K)) @ C
    for k, col in enumerate(iv):
        Q[:, col] = Qv[:, k]
    chain = robot.model.chains[side]
    ic = [names.index(j) for j in chain.joint_names]
    F_phase = design.symbolic_information(chain, Q[:, ic], dsg.w) * (rate / options.camera_rate_hz)
    X = cs.DM(dsg.F + np.diag(1.0 / dsg.prior_var)) + F_phase
    A = dsg.weighting()
    X0 = dsg.F + np.diag(1.0 / dsg.prior_var)
    now = dsg.criterion()
    # what no motion of this chain can lower (the other leg's parameters): the criterion with every parameter
    # the chain sees known; the objective runs from 1 (now) to 0 (that floor), so that a phase on one foot is
    # not judged by the other leg's error, which would leave IPOPT a nearly flat objective
    floor = float(np.trace(A @ np.linalg.inv(X0 + np.diag(1e8 * seen_by(chain, robot.limits(chain.joint_names))
                                                          / dsg.prior_var))))
    objective = (cs.trace(cs.mtimes(cs.DM(A), cs.inv(X))) - floor) / max(now - floor, 1e-12 * now)
    g_fun, lbg, ubg = phase_constraints(robot, side, options, constraints, q_from, q_to, wide)
    x = cs.vec(C)
    solver = cs.nlpsol("plan_excite", "ipopt", {"x": x, "f": objective, "g": g_fun(x)},
                       {"ipopt.hessian_approximation": "limited-memory", "ipopt.print_level": 0, "print_time": 0,
                        "ipopt.max_iter": options.max_iterations, "ipopt.tol": 1e-6,
                        "ipopt.acceptable_tol": 1e-4, "ipopt.sb": "yes"})
    best = None
    for attempt in range(3):
        # a seeded start away from the static posture (where the gradient vanishes); a moving base path starts
        # from its own (checked) path first
        moving = not np.array_equal(q_from, q_to)
        if attempt == 0 and start is not None:
            x0 = np.asarray(start, float)
        else:
            x0 = np.zeros(K * nv) if attempt == 0 and moving else rng.normal(0.0, 0.05 / (attempt + 1), K * nv)
        sol = solver(x0=x0, lbg=lbg, ubg=ubg)
        stats = solver.stats()
        gval = np.asarray(sol["g"]).ravel()
        viol = float(np.max(np.r_[lbg - gval, gval - ubg, 0.0]))
        if viol < 1e-6 and (best is None or float(sol["f"]) < best[1]):
            best = (np.asarray(sol["x"]).ravel(), float(sol["f"]), stats["return_status"], int(stats["iter_count"]))
        if best is not None and stats["success"]:
            break
    if best is None and moving:
        # IPOPT can leave even a feasible start; the move alone (no Fourier terms) is a phase that keeps the bounds
        gval = np.asarray(g_fun(np.zeros(K * nv))).ravel()
        if np.all(gval >= lbg - 1e-9) and np.all(gval <= ubg + 1e-9):
            best = (np.zeros(K * nv), 1.0, "the move alone (IPOPT found no feasible excitation)", 0)
    if best is None:
        raise SolveError(f"no feasible excitation for the {side} support: the constraints (joint limits with "
                         f"{options.limit_margin_rad} rad margin, centre of mass over the sole, swing clearance, "
                         "speed limits) leave no motion; relax them (a larger sole, a smaller margin)")
    coef = best[0].reshape(nv, K).T  # vec is column-major
    t = _times(T, options.rate_hz)
    q = minimum_jerk_move(q_from, q_to, T, t)[0]
    q[:, iv] += basis(t / T, K) @ coef
    if not wide and linear_excess(robot, q, options) > 0:
        return excite(robot, stance, dsg, options, rng, constraints, q_from, q_to, start, wide=True)
    return q, {"side": side, "ipopt": best[2], "iterations": best[3], "coefficients": best[0],
               "margins": "wide" if wide else "fine"}


def linear_excess(robot: Robot, q: np.ndarray, options: PlanOptions) -> float:
    """How far the trajectory ``q`` (full joint vectors at ``rate_hz``) breaks its joint limits with
    ``limit_margin_rad`` (rad), its speed bounds (rad/s) or its acceleration bound (rad/s^2) as the checks of
    :func:`poecal.motion.check` measure them (differences at the motion's rate); 0 if it keeps them all."""
    lim = robot.limits(robot.joint_names)
    lo = np.where(np.isfinite(lim[:, 0]), lim[:, 0] + options.limit_margin_rad, -np.inf)
    hi = np.where(np.isfinite(lim[:, 1]), lim[:, 1] - options.limit_margin_rad, np.inf)
    v = np.diff(q, axis=0) * options.rate_hz
    a = np.diff(v, axis=0) * options.rate_hz
    return float(max(np.max(lo - q, initial=0.0), np.max(q - hi, initial=0.0),
                     np.max(np.abs(v) - speed_bounds(robot, robot.joint_names, options), initial=0.0),
                     np.max(np.abs(a) - options.acceleration_rad_s2, initial=0.0)))


# ----------------------------------------------------------------------------------------------------------------
# the tour: rest-to-rest moves between postures drawn from the whole feasible set

#: The peak speed and acceleration of a minimum-jerk move, per unit step and duration: 15/8 and 10/sqrt(3).
MIN_JERK_PEAKS = (1.875, 10 / np.sqrt(3))


def move_duration(step: np.ndarray, options: PlanOptions, speed_bound: np.ndarray | None = None) -> float:
    """The shortest duration (s) of a minimum-jerk move by ``step`` (per joint) within the acceleration bound
    and the speed bounds (per joint, :func:`speed_bounds`; default ``velocity_rad_s`` for all).

    >>> round(move_duration(np.array([0.5, -0.2]), PlanOptions()), 4)  # the speed bound: 1.875 * 0.5 / 1.0
    0.9375
    >>> round(move_duration(np.array([0.5, -0.2]), PlanOptions(), np.array([1.0, 0.1])), 4)  # 1.875 * 0.2 / 0.1
    3.75
    """
    d = np.abs(step)
    bound = np.full(d.shape, options.velocity_rad_s) if speed_bound is None else speed_bound
    v, a = MIN_JERK_PEAKS
    return float(max(np.max(v * d / bound, initial=0.0),
                     np.sqrt(a * d.max(initial=0.0) / options.acceleration_rad_s2)))


def minimum_jerk_move(q_from: np.ndarray, q_to: np.ndarray, duration_s: float, t: np.ndarray):
    """Joint values, speeds and accelerations at times ``t`` of the minimum-jerk move from ``q_from`` to
    ``q_to`` in ``duration_s`` (at rest at both ends).

    >>> q, qd, qdd = minimum_jerk_move(np.zeros(1), np.ones(1), 2.0, np.array([0.0, 1.0, 2.0]))
    >>> q.ravel().tolist(), qd.ravel().tolist(), np.abs(qdd).ravel().tolist()  # half way at full speed
    ([0.0, 0.5, 1.0], [0.0, 0.9375, 0.0], [0.0, 0.0, 0.0])
    """
    x = np.clip(t / duration_s, 0.0, 1.0)[:, None]
    d = (q_to - q_from)[None, :]
    q = q_from + d * x**3 * (10 - 15 * x + 6 * x**2)
    qd = d * 30 * x**2 * (1 - x) ** 2 / duration_s
    qdd = d * 60 * x * (1 - x) * (1 - 2 * x) / duration_s**2
    return q, qd, qdd


def posture_pool(robot: Robot, stance: Stance, options: PlanOptions, constraints, rng: np.random.Generator,
                 n: int) -> np.ndarray:
    """Up to ``n`` postures (full joint vectors) of single support on ``stance.side`` that keep every static
    constraint of :func:`constraint_functions` (joint limits with the widened margin, the centre of mass over
    the sole, the swing sole above the ground and beside, paper eq. 1): the support chain's joints drawn
    uniformly within their limits, the swing leg's half the time at the lifted posture and half the time
    uniformly too (so that it can balance the robot)."""
    names = robot.joint_names
    side = stance.side
    other = "right" if side == "left" else "left"
    chain_j = [names.index(j) for j in robot.model.chains[side].joint_names]
    swing_j = [names.index(j) for j in robot.legs.chains[other].joint_names if j in names]
    lim = robot.limits(names)
    margin = SAMPLED_MARGIN * options.limit_margin_rad
    lo = np.where(np.isfinite(lim[:, 0]), lim[:, 0] + margin, -np.pi)
    hi = np.where(np.isfinite(lim[:, 1]), lim[:, 1] - margin, np.pi)
    f_con, lo_c, hi_c = constraints.static, constraints.lo, constraints.hi
    batch_n, found, drawn = 100_000, [], 0
    f_batch = f_con.map(batch_n)  # built once: the same size every draw
    while sum(len(x) for x in found) < n and drawn < 40 * batch_n:
        Q = np.tile(stance.up, (batch_n, 1))
        Q[:, chain_j] = rng.uniform(lo[chain_j], hi[chain_j], (batch_n, len(chain_j)))
        free = rng.random(batch_n) < 0.5
        Q[np.ix_(free, swing_j)] = rng.uniform(lo[swing_j], hi[swing_j], (int(free.sum()), len(swing_j)))
        G = np.asarray(f_batch(Q.T)).T
        found.append(Q[np.all((G >= lo_c) & (G <= hi_c), axis=1)])
        drawn += batch_n
    return np.vstack(found)[:n]


def feasible_move(q_from: np.ndarray, q_to: np.ndarray, duration_s: float, options: PlanOptions,
                  constraints) -> np.ndarray | None:
    """The minimum-jerk move's samples at ``rate_hz`` (without its end point) if every one keeps the static
    constraints and the zero-moment point over the sole, else None."""
    c = constraints
    f_con, lo_c, hi_c, f_zmp, lo_z, hi_z = c.static, c.lo, c.hi, c.zmp, c.zmp_lo, c.zmp_hi
    t = np.arange(int(round(duration_s * options.rate_hz))) / options.rate_hz
    q, qd, qdd = minimum_jerk_move(q_from, q_to, duration_s, t)
    G = np.asarray(batch.mapped(f_con, t.size)(q.T)).T  # every move of a phase has the same size: built once
    if not np.all((G >= lo_c) & (G <= hi_c)):
        return None
    Z = np.asarray(batch.mapped(f_zmp, t.size)(q.T, qd.T, qdd.T)).T
    return q if np.all((Z >= lo_z) & (Z <= hi_z)) else None


def next_posture(robot: Robot, stance: Stance, dsg: Design, options: PlanOptions, rng: np.random.Generator,
                 constraints, here: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """Where the next excitation phase on ``stance.side`` travels from ``here``: of ``candidates`` random
    postures of ``pool``, the one whose minimum-jerk move in ``excite_s`` (at most 70 % of the speed bounds:
    the excitation needs the rest) keeps every constraint at every sample, leaves a feasible way back to
    ``stance.up``, and lowers the design criterion (:class:`Design`) most by itself; ``stance.up`` if none does."""
    names = robot.joint_names
    chain = robot.model.chains[stance.side]
    ic = [names.index(j) for j in chain.joint_names]
    step = max(1, int(round(options.rate_hz / options.camera_rate_hz)))
    A = dsg.weighting()
    X = dsg.F + np.diag(1.0 / dsg.prior_var)
    T = options.excite_s
    bounds = speed_bounds(robot, names, options)
    best = (np.inf, stance.up)
    for k in rng.choice(pool.shape[0], min(options.candidates, pool.shape[0]), replace=False):
        target = pool[k]
        if (move_duration(target - here, options, bounds) > 0.7 * T
                or move_duration(stance.up - target, options, bounds) > 0.7 * T):
            continue
        move = feasible_move(here, target, T, options, constraints)
        if move is None or feasible_move(target, stance.up, T, options, constraints) is None:
            continue
        qc = np.vstack([move, target])[::step][:, ic]
        f = float(np.trace(A @ np.linalg.inv(X + design.information(chain, qc[:-1], qc[1:], dsg.w))))
        if f < best[0]:
            best = (f, target)
    return best[1]


# ----------------------------------------------------------------------------------------------------------------
# the plan


@dataclass(frozen=True, eq=False)
class Plan:
    motion: Motion
    summary: dict
    history: dict  # time_s, predicted random-configuration error (mm) after each phase


def check_robot(robot: Robot, options: PlanOptions) -> None:
    """One-line errors for a robot the planner cannot plan for as given, before any work: a chain joint without
    a range (a plan would assume +-pi, far beyond a real hip or knee), a range the limit margin leaves empty,
    or a camera on a leg (the planner moves the legs under a camera it assumes on the upper body)."""
    names = tuple(dict.fromkeys(j for c in robot.model.chains.values() for j in c.joint_names))
    lim = robot.limits(names)
    where = robot.spec.urdf
    missing = [j for j, (lo, hi) in zip(names, lim) if not (np.isfinite(lo) and np.isfinite(hi))]
    if missing:
        raise InputError(f"{where}: joint {missing[0]!r}{f' (and {len(missing) - 1} more)' if len(missing) > 1 else ''}"
                         " has no <limit lower upper>; a plan keeps every joint inside its range, so give the "
                         "robot's real limits in the URDF")
    margin = SAMPLED_MARGIN * options.limit_margin_rad
    narrow = [(j, hi - lo) for j, (lo, hi) in zip(names, lim) if hi - lo <= 2 * margin]
    if narrow:
        j, width = narrow[0]
        raise InputError(f"{where}: joint {j!r} has a range of {width:.3g}, which the limit margin "
                         f"({options.limit_margin_rad:g} rad, {SAMPLED_MARGIN:g}x at the pool's postures) leaves "
                         "empty: give a smaller --limit-margin")
    for side, other in (("left", "right"), ("right", "left")):
        chain = set(robot.model.chains[side].joint_names)
        own, foreign = set(robot.legs.chains[side].joint_names), set(robot.legs.chains[other].joint_names)
        if not own <= chain or chain & foreign:
            raise InputError(f"{where}: the camera link {robot.spec.camera!r} is on a leg (the {side} sole -> camera "
                             "chain does not run through the pelvis); a plan moves the legs under a camera on the "
                             "upper body: give the head camera's link as --camera")


def plan(robot: Robot, options: PlanOptions = PlanOptions(), progress: Callable[[str], None] | None = None) -> Plan:
    """The motion of the module docstring for ``robot``, its checks and what it is predicted to determine."""
    say = progress or (lambda _m: None)
    t0 = time.perf_counter()
    check_robot(robot, options)
    rng = np.random.default_rng(options.seed)
    stances, neutral, feet = stance_postures(robot, options)
    limits = {k: robot.limits(c.joint_names) for k, c in robot.model.chains.items()}
    S = design.random_sensitivity(robot.model, limits, n=200, seed=options.seed)
    prior_var = design.prior_variance(robot.model.param_names, options.prior[0], options.prior[1])
    w = residual.weights(*options.noise)
    dsg = Design(S, prior_var, w, np.zeros((robot.model.n_params,) * 2), walk_sensitivity(robot, options.seed),
                 options.walk_weight)
    cons = {s: constraint_functions(robot, s, options) for s in ("left", "right")}
    segments: list[tuple[np.ndarray, str, str]] = []  # (q, support label, kind)
    T_neutral = np.eye(4)
    T_neutral[2, 3] = options.crouch * _footprints(robot)[1]
    # the transfers and lifts slowed where the speed bounds need it, so that the schedule is known up front
    lift_s, transfer_s = options.lift_s, options.transfer_s
    for side, other in (("left", "right"), ("right", "left")):
        st, so = stances[side], stances[other]
        lift_s = slowed(robot, lambda T: lift(robot, feet, st, replace(options, lift_s=T)), lift_s, side, options)
        transfer_s = slowed(robot, lambda T: transfer(robot, feet, so.down, st.down, so.T_world_pelvis,
                                                      st.T_world_pelvis, T, options.rate_hz),
                            transfer_s, "double", options)
        transfer_s = 2 * slowed(robot, lambda T: transfer(robot, feet, neutral, st.down, T_neutral, st.T_world_pelvis,
                                                          T, options.rate_hz), transfer_s / 2, "double", options)
    options = replace(options, lift_s=lift_s, transfer_s=transfer_s)
    capped = {j: v for j, v in zip(robot.joint_names, robot.velocity_limits()) if v < options.velocity_rad_s}
    if capped:  # a plausible URDF in the wrong unit shows here, before the plan is slow for no visible reason
        say("speed bounds from the URDF's <limit velocity>, below --velocity "
            f"{options.velocity_rad_s:g}: " + ", ".join(f"{j} {v:g}" for j, v in capped.items()))
    say(f"transfers of {transfer_s:.1f} s, lifts of {lift_s:.1f} s (the speed and balance bounds)")
    # stances of about stance_s, at least one per foot, filling the duration (a stance costs one transfer and two
    # lifts, which the support chains cannot see: few stances, each holding several excitation phases)
    overhead = options.transfer_s + 2 * options.lift_s
    n_stances = max(2, int(round(options.duration_s / options.stance_s)))
    per_stance = options.duration_s / n_stances - overhead
    n_excite = max(1, int(round(per_stance / options.excite_s)))
    excite_s = per_stance / n_excite
    if excite_s < MIN_EXCITE_S:
        raise InputError(f"a plan of {options.duration_s:g} s cannot hold an excitation phase of "
                         f"{MIN_EXCITE_S:g} s on each foot: the transfers ({options.transfer_s:.1f} s) and lifts "
                         f"({options.lift_s:.1f} s) the speed and balance bounds need take "
                         f"{2 * overhead:.1f} s; give --duration {2 * (overhead + MIN_EXCITE_S):.0f} or more")
    opts = replace(options, excite_s=excite_s)
    say(f"{n_stances} stances alternating the support foot, each {n_excite} excitation phase(s) of "
        f"{opts.excite_s:.1f} s; nominal model: predicted random-configuration error {dsg.error_m() * 1e3:.1f} mm "
        "(RMS)")
    q_prev, T_prev = neutral, T_neutral
    t_now = 0.0
    half = opts.transfer_s / 2
    # what each point of the history adds (so that the refinement can replace a phase's share) and the phases
    times, increments, phases = [0.0], [np.zeros_like(dsg.F)], []
    pools: dict[str, np.ndarray] = {}
    for k in range(n_stances):
        side = ("left", "right")[k % 2]
        st = stances[side]
        dt = half if k == 0 else opts.transfer_s
        segments.append((transfer(robot, feet, q_prev, st.down, T_prev, st.T_world_pelvis, dt, opts.rate_hz),
                         "double", "transfer"))
        F_start = dsg.F.copy()
        up = lift(robot, feet, st, opts)
        segments.append((up, side, "lift"))
        dsg.add(robot, up, side, opts.rate_hz, opts.camera_rate_hz)
        here = st.up
        for e in range(n_excite):
            target = st.up
            if e < n_excite - 1:
                if side not in pools:
                    pools[side] = posture_pool(robot, st, opts, cons[side], rng, opts.pool)
                target = next_posture(robot, st, dsg, opts, rng, cons[side], here, pools[side])
            F_before = dsg.F.copy()
            q_ex, rep = excite(robot, st, dsg, opts, rng, cons[side], here, target)
            segments.append((q_ex, side, "excite"))
            dsg.add(robot, q_ex, side, opts.rate_hz, opts.camera_rate_hz)
            phases.append({"segment": len(segments) - 1, "stance": st, "q_from": here, "q_to": target,
                           "coefficients": rep.pop("coefficients"), "F": dsg.F - F_before, "record": len(times),
                           "report": rep})
            here = target
            if e == n_excite - 1:
                down = lift(robot, feet, st, opts, down=True)
                segments.append((down, side, "lower"))
                dsg.add(robot, down, side, opts.rate_hz, opts.camera_rate_hz)
            t_now += (dt + opts.lift_s if e == 0 else 0.0) + opts.excite_s + (opts.lift_s if e == n_excite - 1 else 0.0)
            times.append(t_now)
            increments.append(dsg.F - F_start)
            F_start = dsg.F.copy()
            say(f"stance {k + 1}/{n_stances} ({side} support), phase {e + 1}/{n_excite}: predicted "
                f"random-configuration error {dsg.error_m() * 1e3:.2f} mm (criterion {dsg.criterion():.4e}); "
                f"{rep['ipopt']} after {rep['iterations']} iterations")
        q_prev, T_prev = st.down, st.T_world_pelvis
    # the sequential design chose each phase knowing only the phases before it: each pass re-optimises every
    # phase but the last knowing all the others (same ends, so the motion stays C2), from its own coefficients,
    # and keeps the new one only where the whole plan's criterion drops
    for r in range(opts.refine_passes):
        for i, ph in enumerate(phases[:-1]):
            side = ph["stance"].side
            rest = dsg.F - ph["F"]
            trial = replace(dsg, F=rest.copy())
            q_ex, rep = excite(robot, ph["stance"], trial, opts, rng, cons[side], ph["q_from"], ph["q_to"],
                               start=ph["coefficients"])
            x = rep.pop("coefficients")
            trial.add(robot, q_ex, side, opts.rate_hz, opts.camera_rate_hz)
            kept = trial.criterion() < dsg.criterion()
            if kept:
                increments[ph["record"]] = increments[ph["record"]] + (trial.F - rest) - ph["F"]
                segments[ph["segment"]] = (q_ex, side, "excite")
                ph.update(coefficients=x, F=trial.F - rest, report={**rep, "refined": r + 1})
                dsg.F = trial.F
            say(f"refinement {r + 1}/{opts.refine_passes}, phase {i + 1}/{len(phases) - 1} ({side} support): "
                f"predicted random-configuration error {dsg.error_m() * 1e3:.2f} mm (criterion {dsg.criterion():.4e})"
                + ("" if kept else "; the earlier phase kept"))
    reports = [ph["report"] for ph in phases]
    history = {"time_s": times, "random_rms_mm": [], "walk_rms_mm": []}
    probe = replace(dsg, F=np.zeros_like(dsg.F))
    for inc in increments:
        probe.F = probe.F + inc
        history["random_rms_mm"].append(probe.error_m() * 1e3)
        history["walk_rms_mm"].append(probe.walk_error_m() * 1e3)
    segments.append((transfer(robot, feet, q_prev, neutral, T_prev, T_neutral, half, opts.rate_hz), "double",
                     "transfer"))
    q = np.vstack([s[0] for s in segments])
    support = np.concatenate([np.full(s[0].shape[0], s[1]) for s in segments])
    motion = Motion(np.arange(q.shape[0]) / opts.rate_hz, robot.joint_names, q, support)
    checks = motion_mod.check(robot, motion, opts.feet)
    summary = {
        "kind": "plan", "robot": {**robot.spec.to_json(), "urdf": results.NOMINAL_URDF,
                                  "source_urdf": str(robot.spec.urdf)},
        "duration_s": motion.duration_s, "rate_hz": opts.rate_hz, "phases": reports,
        "criterion": (f"A-optimal: tr(A (F + D^-1)^-1), A = S_random / e_random^2 + {opts.walk_weight:g} S_walk / "
                      "e_walk^2: the squared predicted RMS position error of the calibrated model on random pairs "
                      "of leg configurations within the joint limits, relative to the nominal model's e_random, "
                      "plus the same on the frame pairs of a walk; F the Fisher information of the consecutive "
                      "camera frames in single support, D the prior (sequential design, one excitation phase at "
                      "a time)"),
        "design": {"noise_std": {"rot_rad": opts.noise[0], "trans_m": opts.noise[1]},
                   "prior_std": {"trans_m": opts.prior[0], "rot_rad": opts.prior[1]},
                   "camera_rate_hz": opts.camera_rate_hz},
        "checks": checks, "options": _options_json(opts), "plan_time_s": time.perf_counter() - t0,
    }
    return Plan(motion, summary, history)


def _options_json(options: PlanOptions) -> dict:
    d = asdict(options)
    d["feet"] = asdict(options.feet)
    return d


def predicted(robot: Robot, motion: Motion, options: PlanOptions) -> dict:
    """What calibrating from the motion, and from a plain walk of the same duration, is predicted to give: both
    simulated on the nominal robot without noise and run through the calibration's pipeline (support detection,
    consecutive pairs); from their information and the design prior, the predicted RMS position error (the
    error's std; m -> mm) on random configurations and on a walk's frame pairs, the directions determined
    (posterior std below half the prior's, as :func:`poecal.identify.classify` counts them), the parameters
    leading them and the directions left weak; and the nominal model's errors."""
    limits = {k: robot.limits(c.joint_names) for k, c in robot.model.chains.items()}
    S = design.random_sensitivity(robot.model, limits, n=200, seed=options.seed + 1)
    S_walk = walk_sensitivity(robot, options.seed + 1)
    names = robot.model.param_names
    prior_var = design.prior_variance(names, options.prior[0], options.prior[1])
    w = residual.weights(*options.noise)
    zero = np.zeros_like(S)
    out = {"nominal": {"random_rms_mm": design.predicted_error(S, zero, prior_var) * 1e3,
                       "walk_rms_mm": design.predicted_error(S_walk, zero, prior_var) * 1e3, "determined": 0}}
    gait = sim_mod.Gait(duration_s=motion.duration_s, camera_rate_hz=options.camera_rate_hz)
    for name, sim in (("plan", sim_mod.simulate_motion(robot, motion, sim_mod.Noise(), actual=robot.model.nominal,
                                                       camera_rate_hz=options.camera_rate_hz)),
                      ("walk", sim_mod.simulate(robot, gait, sim_mod.Noise(), seed=1, actual=robot.model.nominal))):
        prep = prepare_logs(robot, sim.joint_log(), sim.pose_log())
        F = np.zeros_like(S)
        for side, (qa, qb, _) in prep.observations.pairs.items():
            F += design.information(robot.model.chains[side], qa, qb, w)
        lam, V = np.linalg.eigh(F)
        lam = np.where(lam > 1e-14 * lam.max(), lam, 0.0)  # rounding, not information (as the solver's own SVD)
        root = (V * np.sqrt(lam)) @ V.T  # root.T @ root = F
        ident = identify.classify(root, names, np.sqrt(prior_var), 1.0)
        out[name] = {"random_rms_mm": design.predicted_error(S, F, prior_var) * 1e3,
                     "walk_rms_mm": design.predicted_error(S_walk, F, prior_var) * 1e3,
                     "determined": ident.rank, "visible": ident.structural_rank,
                     "leading_parameters": list(ident.base_parameters),
                     "weak": ident.structural_rank - ident.rank,
                     "weak_directions": [d["label"] for d in ident.null_directions if d["kind"] == "weak"][:10],
                     "pairs": {k: int(v[0].shape[0]) for k, v in prep.observations.pairs.items()}}
    return out


def describe(robot: Robot, p: Plan, options: PlanOptions) -> dict:
    """``plan.json``: the plan's summary with its predicted gain (:func:`predicted`) and design history."""
    return {**p.summary, "predicted": predicted(robot, p.motion, options), "history": p.history}


def write_files(folder: Path, robot: Robot, p: Plan, summ: dict) -> list[str]:
    """Write a plan folder's files into ``folder``: ``motion.csv``, ``plan.json``, ``plan.png``, ``robot.json``
    and ``nominal.urdf`` (so that ``poecal simulate --robot DIR --motion DIR/motion.csv`` runs it); returns
    their names."""
    from ..outputs import report as report_mod

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    motion_mod.write_motion(folder / MOTION, p.motion)
    files.write_text(folder / results.NOMINAL_URDF, robot.description.text)
    spec = {**robot.spec.to_json(), "urdf": results.NOMINAL_URDF, "actual_parameters": None}
    files.write_text(folder / "robot.json", json.dumps(spec, indent=1))
    files.write_text(folder / PLAN_JSON, json.dumps(summ, indent=1, default=results.json_default))
    chains = {k: list(c.joint_names) for k, c in robot.model.chains.items()}
    figures = report_mod.plan_figure(folder, p.motion, summ, chains)
    return [MOTION, results.NOMINAL_URDF, "robot.json", PLAN_JSON, *figures]


def run(spec: RobotSpec, options: PlanOptions, out, progress: Callable[[str], None] | None = None) -> dict:
    """Plan, check, predict and write the plan folder ``out`` (all or nothing; see :func:`write_files`)."""
    say = progress or (lambda _m: None)
    results.check_destination(out, [spec.urdf], "plan")
    robot = Robot.load(spec)
    say(f"planning {options.duration_s:g} s for {robot.description.name}: {len(robot.joint_names)} joints on the "
        "chains" + ("" if motion_mod.has_inertials(robot.description) else
                    "; the URDF has no inertials: the pelvis stands in for the centre of mass"))
    p = plan(robot, options, say)
    say("predicting the calibration from the plan and from a walk of the same duration")
    summ = describe(robot, p, options)
    with results.writing(out, "plan", [spec.urdf]) as w:
        for name in write_files(w.folder, robot, p, summ):
            w.path(name)
    return summ
