"""Postures on two fixed footprints: the stances, the transfers and lifts between them by inverse kinematics, the
pool of feasible single-support postures and the moves between them that keep every constraint.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from .. import inverse_kinematics
from ..errors import InputError, SolveError
from ..geometry import batch, lie
from ..geometry.robot import Robot
from ..walking import motion as motion_mod
from ..walking.motion import Motion, minimum_jerk, minimum_jerk_move
from .options import MAX_SEGMENT_S, SAMPLED_MARGIN, PlanOptions
from .trajectory import sample_times, speed_bounds

__all__ = ['Stance', 'footprints', 'full_vector', 'ik_legs', 'com_world', 'stance_postures', 'stance_at', 'PELVIS_ROLLS_RAD', 'transfer', 'lift', 'slowed', 'posture_pool', 'feasible_move']


@dataclass(frozen=True, eq=False)
class Stance:
    """The postures of one support side: weight over its sole with both feet down (``down``) and with the
    swing sole lifted (``up``), as full joint vectors in ``Robot.joint_names`` order."""

    side: str
    down: np.ndarray
    up: np.ndarray
    T_world_pelvis: np.ndarray


def footprints(robot: Robot) -> tuple[dict, float, float]:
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


def full_vector(robot: Robot, parts: dict[str, np.ndarray]) -> np.ndarray:
    """A joint vector in ``robot.joint_names`` order from {chain side: its joint values} (legs chains)."""
    names = robot.joint_names
    q = np.zeros(len(names))
    for side, values in parts.items():
        for j, v in zip(robot.legs.chains[side].joint_names, values):
            q[names.index(j)] = v
    return q


def ik_legs(robot: Robot, T_world_pelvis: np.ndarray, soles: dict[str, np.ndarray], q0: dict) -> dict:
    """Both legs' joints (N, 6 each) for pelvis poses (N, 4, 4) and sole poses {side: (N, 4, 4)}."""
    out = {}
    inv_p = np.linalg.inv(T_world_pelvis)
    for side, T_sole in soles.items():
        chain = robot.legs.chains[side]
        lim = robot.limits(chain.joint_names)
        lim = np.where(np.isfinite(lim), lim, [-np.inf, np.inf])
        out[side] = inverse_kinematics.solve_ik(chain, inv_p @ T_sole, q0[side], lim, iterations=60)
    return out


def com_world(robot: Robot, q: np.ndarray, base_side: str, T_world_base: np.ndarray) -> np.ndarray:
    m = Motion(np.zeros(1), robot.joint_names, q[None], np.array(["double"]))
    base = robot.spec.left_foot if base_side == "left" else robot.spec.right_foot
    c = motion_mod.centre_of_mass(robot, m, base)[0]
    return T_world_base[:3, :3] @ c + T_world_base[:3, 3]


#: Pelvis rolls tried toward the support sole [rad]; the first that keeps every joint inside its range by the wide
#: phase margin (``SAMPLED_MARGIN`` times ``limit_margin_rad``: an excitation phase starts and ends there) wins. An
#: upright pelvis carried over one sole tilts the support leg by the hip's offset over the leg's length and the
#: lifted foot, held flat, asks as much of the swing ankle (Unitree G1: 0.27 rad of its +-0.262 rad ankle roll); a
#: rolled pelvis carries the upper body's mass over the sole with less of that tilt, as people stand on one foot.
PELVIS_ROLLS_RAD = np.linspace(0.0, 0.4, 17)


def stance_postures(robot: Robot, options: PlanOptions) -> tuple[dict[str, Stance], np.ndarray, dict]:
    """The two stances and the neutral standing posture (weight between the feet), and the footprints: per side
    the pelvis upright over the support sole, or rolled toward it (:data:`PELVIS_ROLLS_RAD`) where upright
    leaves a joint nearer to its limit than an excitation phase's margins allow."""
    feet, leg_height, _ = footprints(robot)
    h = options.crouch * leg_height
    legs = robot.legs.chains
    mid = {s: np.where(np.isfinite(robot.limits(legs[s].joint_names)).all(1),
                       robot.limits(legs[s].joint_names).mean(1), 0.0) for s in ("left", "right")}
    T_p = np.eye(4)
    T_p[2, 3] = h
    q_n = ik_legs(robot, T_p[None], {s: feet[s][None] for s in feet}, mid)
    neutral = full_vector(robot, {s: q_n[s][0] for s in q_n})
    lim = robot.limits(robot.joint_names)
    stances = {}
    for side in ("left", "right"):
        best, why = None, ""
        for roll in PELVIS_ROLLS_RAD:
            try:
                st = stance_at(robot, options, side, feet, h, {s: q_n[s][0] for s in q_n}, roll)
            except InputError as e:  # the walking simulator's advice ("change the gait") names no plan option
                why = why or str(e).split(";")[0].removeprefix("the gait ")  # which joint, how far, its limits
                continue
            margin = min(float(np.min(np.minimum(q - lim[:, 0], lim[:, 1] - q))) for q in (st.up, st.down))
            if best is None or margin > best[0]:
                best = (margin, st)
            if margin >= SAMPLED_MARGIN * options.limit_margin_rad:
                break
        if best is None:
            raise InputError(f"the planner's stance on the {side} sole (the pelvis over it, upright or rolled by "
                             f"up to {PELVIS_ROLLS_RAD[-1]:.2f} rad) is beyond this robot's joint limits (it {why}); "
                             "poecal plan cannot plan this robot yet")
        stances[side] = best[1]
    return stances, neutral, feet


def stance_at(robot: Robot, options: PlanOptions, side: str, feet: dict, height_m: float, q0: dict,
              roll_rad: float) -> Stance:
    """The stance on ``side`` with the pelvis rolled by ``roll_rad`` toward that sole (0: upright), its position
    moved until the centre of mass is over the sole (both with the swing sole lifted and with it down)."""
    other = "right" if side == "left" else "left"
    T_p = np.eye(4)
    T_p[:3, :3] = np.asarray(lie.exp(np.r_[(-roll_rad if side == "left" else roll_rad), 0.0, 0.0, 0, 0, 0])
                             ).reshape(4, 4)[:3, :3]
    T_p[:3, 3] = [0.0, feet[side][1, 3], height_m]
    lifted = feet[other].copy()
    lifted[2, 3] = options.lift
    for _ in range(8):  # the pelvis moved until the centre of mass is over the support sole
        qu = ik_legs(robot, T_p[None], {side: feet[side][None], other: lifted[None]}, q0)
        up = full_vector(robot, {s: qu[s][0] for s in qu})
        err = com_world(robot, up, side, feet[side])[:2] - feet[side][:2, 3]
        if np.abs(err).max() < 1e-5:
            break
        T_p[:2, 3] -= err
        q0 = {s: qu[s][0] for s in qu}
    qd = ik_legs(robot, T_p[None], {side: feet[side][None], other: feet[other][None]}, q0)
    return Stance(side, full_vector(robot, {s: qd[s][0] for s in qd}), up, T_p.copy())


def transfer(robot: Robot, feet: dict, q_from: np.ndarray, q_to: np.ndarray, T_from: np.ndarray,
             T_to: np.ndarray, duration_s: float, rate_hz: float) -> np.ndarray:
    """Double support: the pelvis from ``T_from`` to ``T_to`` (minimum jerk), both soles on their footprints."""
    t = sample_times(duration_s, rate_hz)
    a = minimum_jerk(t / duration_s)
    T_p = np.tile(T_from, (t.size, 1, 1))
    xi = np.asarray(lie.log(np.linalg.inv(T_from) @ T_to)).reshape(6)
    T_p = T_p @ np.asarray([np.asarray(lie.exp(ak * xi)) for ak in a])
    names = robot.joint_names
    q0 = {s: np.array([q_from[names.index(j)] for j in robot.legs.chains[s].joint_names]) for s in feet}
    qs = ik_legs(robot, T_p, {s: np.tile(feet[s], (t.size, 1, 1)) for s in feet}, q0)
    q = np.tile(q_from, (t.size, 1))
    for s in feet:
        for k, j in enumerate(robot.legs.chains[s].joint_names):
            q[:, names.index(j)] = qs[s][:, k]
    return q


def lift(robot: Robot, feet: dict, stance: Stance, options: PlanOptions, down: bool = False) -> np.ndarray:
    """Single support: the swing sole straight up by ``lift_m`` (or down), the support leg still."""
    t = sample_times(options.lift_s, options.rate_hz)
    a = minimum_jerk(t / options.lift_s)
    if down:
        a = 1 - a
    other = "right" if stance.side == "left" else "left"
    T_sole = np.tile(feet[other], (t.size, 1, 1))
    T_sole[:, 2, 3] += a * options.lift
    names = robot.joint_names
    chain = robot.legs.chains[other]
    q0 = {other: np.array([stance.down[names.index(j)] for j in chain.joint_names])}
    qs = ik_legs(robot, np.tile(stance.T_world_pelvis, (t.size, 1, 1)), {other: T_sole}, q0)
    q = np.tile(stance.down, (t.size, 1))
    for k, j in enumerate(chain.joint_names):
        q[:, names.index(j)] = qs[other][:, k]
    return q


def slowed(robot: Robot, segment: Callable[[float], np.ndarray], duration_s: float, support: str,
           options: PlanOptions) -> float:
    """The shortest duration from ``duration_s`` up at which the minimum-jerk ``segment(T)`` (its joint
    trajectory over T seconds, on ``support``) keeps the speed and acceleration bounds, its zero-moment point
    inside the support polygon by the balance margin and the joints' torques within their share of the URDF
    efforts (speed scales with 1/T, acceleration, the ZMP's offset from the centre of mass and the torques'
    inertial part with 1/T^2)."""
    T = duration_s
    for _ in range(20):
        q = segment(T)
        m = Motion(np.arange(q.shape[0]) / options.rate_hz, robot.joint_names, q, np.full(q.shape[0], support))
        c = motion_mod.check(robot, m, options.feet)
        v_share = np.abs(np.diff(q, axis=0)).max(axis=0) * options.rate_hz / speed_bounds(robot, robot.joint_names,
                                                                                           options)
        factor = max(1.0, float(v_share.max()), np.sqrt(c["acceleration_max"] / options.acceleration_rad_s2))
        if c["zmp_margin_min_m"] < options.feet.com_margin_m or c["effort_share_max"] > options.effort_share:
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
                     f"({options.feet.com_margin_m} m) and the joints within {options.effort_share:g} of their URDF "
                     "efforts (--effort-share): check the sole size (--sole), the feet links and the URDF's "
                     "<limit effort>")


def posture_pool(robot: Robot, stance: Stance, options: PlanOptions, constraints, rng: np.random.Generator,
                 n: int) -> np.ndarray:
    """Up to ``n`` postures (full joint vectors) of single support on ``stance.side`` that keep every static
    constraint of :func:`constraint_functions` (joint limits with the widened margin, the centre of mass over
    the sole, the swing sole above the ground and beside, paper eq. 1) and its dynamic ones at rest (the joints'
    torques within their share of the URDF efforts): the support chain's joints drawn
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
        ok = Q[np.all((G >= lo_c) & (G <= hi_c), axis=1)]
        if ok.shape[0]:  # ... and held at rest within the joints' efforts (the dynamic rows at rest)
            rest = np.zeros_like(ok.T)
            D = np.asarray(constraints.dynamic.map(ok.shape[0])(ok.T, rest, rest)).T  # a size per draw: not cached
            ok = ok[np.all((D >= constraints.dynamic_lo) & (D <= constraints.dynamic_hi), axis=1)]
        found.append(ok)
        drawn += batch_n
    return np.vstack(found)[:n]


def feasible_move(q_from: np.ndarray, q_to: np.ndarray, duration_s: float, options: PlanOptions,
                  constraints) -> np.ndarray | None:
    """The minimum-jerk move's samples at ``rate_hz`` (without its end point) if every one keeps the static
    constraints and the zero-moment point over the sole, else None."""
    c = constraints
    f_con, lo_c, hi_c, f_dyn, lo_d, hi_d = c.static, c.lo, c.hi, c.dynamic, c.dynamic_lo, c.dynamic_hi
    t = np.arange(int(round(duration_s * options.rate_hz))) / options.rate_hz
    q, qd, qdd = minimum_jerk_move(q_from, q_to, duration_s, t)
    G = np.asarray(batch.mapped(f_con, t.size)(q.T)).T  # every move of a phase has the same size: built once
    if not np.all((G >= lo_c) & (G <= hi_c)):
        return None
    Z = np.asarray(batch.mapped(f_dyn, t.size)(q.T, qd.T, qdd.T)).T
    return q if np.all((Z >= lo_d) & (Z <= hi_d)) else None
