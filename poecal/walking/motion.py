"""A planned motion: joint trajectories of both legs (and the upper body on the chains) with the support foot
at each instant, as ``motion.csv`` (``time`` in seconds, one column per joint, ``support`` in left / right /
double), and the checks that a robot can execute it.

:func:`check` measures every constraint a plan promises on the nominal kinematics: joint values within the
limits (with a margin), bounded joint velocities and accelerations, the swing sole above the support sole's
ground plane in single support, both soles flat on one plane in double support, and the centre of mass (from
the URDF's inertials; the pelvis where the URDF has none) over the support polygon with a margin.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import casadi as cs
import numpy as np

from .. import files
from ..errors import InputError
from ..geometry import batch, inertia
from .data import read_columns

__all__ = ["SUPPORTS", "Motion", "write_motion", "read_motion", "minimum_jerk", "minimum_jerk_move",
           "Feet", "centre_of_mass", "has_inertials", "pelvis_function", "signed_distance_inside", "convex_hull",
           "zero_moment_point", "bodies_zero_moment_point", "effort_shares", "body_positions", "check"]

SUPPORTS = ("left", "right", "double")


@dataclass(frozen=True, eq=False)
class Motion:
    """Joint trajectories (N, n) at increasing times (N,), and the support label of each sample."""

    time_s: np.ndarray
    joint_names: tuple[str, ...]
    q: np.ndarray
    support: np.ndarray  # str: left / right / double
    path: Path | None = field(default=None, compare=False)

    @property
    def duration_s(self) -> float:
        return float(self.time_s[-1] - self.time_s[0])

    @property
    def rate_hz(self) -> float:
        return float(1.0 / np.median(np.diff(self.time_s)))

    def column(self, joint: str) -> np.ndarray:
        return self.q[:, self.joint_names.index(joint)]

    def select(self, names: Sequence[str]) -> np.ndarray:
        """(N, len(names)) the trajectories of ``names``."""
        return self.q[:, [self.joint_names.index(j) for j in names]]


def write_motion(path: str | os.PathLike, motion: Motion) -> Path:
    """``motion.csv``: ``time`` (s), one column per joint (rad, prismatic m), ``support`` (atomic)."""
    path = Path(path)
    head = ",".join(["time", *motion.joint_names, "support"])
    lines = [head] + [",".join([repr(float(t)), *(repr(float(v)) for v in row), str(s)])
                      for t, row, s in zip(motion.time_s, motion.q, motion.support)]
    files.write_text(path, "\n".join(lines) + "\n")
    return path


def read_motion(path: str | os.PathLike, joint_names: Sequence[str]) -> Motion:
    """A ``motion.csv`` with the columns ``joint_names``; one-line errors for what a robot could not execute as
    given (times not increasing, values not finite, an unknown support label, a missing joint)."""
    import csv

    path = Path(path)
    cols, names, first_row = read_columns(path, "motion", ["time", *joint_names], required=["time", *joint_names])
    missing = [c for c in ["time", *joint_names] if c not in names]
    if missing:
        raise InputError(f"{path}: no column {', '.join(repr(c) for c in missing[:4])}"
                         f"{' ...' if len(missing) > 4 else ''}; a motion has 'time', one column per chain joint "
                         "(named as in the URDF) and 'support'")
    if "support" not in names:
        raise InputError(f"{path}: no 'support' column; give left, right or double for every row")
    with open(path, newline="", encoding="utf-8-sig") as f:
        reader = csv.reader(f)
        header = next(reader)
        k = header.index("support")
        support = np.array([row[k].strip() for row in reader if row])
    bad = [i for i, s in enumerate(support) if s not in SUPPORTS]
    if bad:
        raise InputError(f"{path}: row {first_row + bad[0]} has support {str(support[bad[0]])!r}; use one of "
                         f"{', '.join(SUPPORTS)}")
    t = cols["time"]
    if t.size < 2 or not np.all(np.diff(t) > 0):
        i = int(np.argmax(np.diff(t) <= 0)) if t.size >= 2 else 0
        raise InputError(f"{path}: 'time' does not increase at row {first_row + i + 1}; one row per instant, in order")
    q = np.column_stack([cols[j] for j in joint_names])
    for j, name in enumerate(joint_names):
        nf = np.flatnonzero(~np.isfinite(q[:, j]))
        if nf.size:
            raise InputError(f"{path}: column {name!r} row {first_row + nf[0]} is not a finite number")
    return Motion(t, tuple(joint_names), q, support, path)


# ----------------------------------------------------------------------------------------------------------------
# constraints


def minimum_jerk(x: np.ndarray) -> np.ndarray:
    """The minimum-jerk blend ``10 x^3 - 15 x^4 + 6 x^5`` of the share ``x`` of a rest-to-rest move (clipped to
    [0, 1]): at rest, with zero acceleration, at both ends.

    >>> minimum_jerk(np.array([-1.0, 0.0, 0.5, 1.0, 2.0])).tolist()
    [0.0, 0.0, 0.5, 1.0, 1.0]
    """
    x = np.clip(x, 0.0, 1.0)
    return x**3 * (10 - 15 * x + 6 * x**2)


def minimum_jerk_move(q_from: np.ndarray, q_to: np.ndarray, duration_s: float, t: np.ndarray):
    """Joint values, speeds and accelerations at times ``t`` of the minimum-jerk move from ``q_from`` to
    ``q_to`` in ``duration_s`` (at rest at both ends).

    >>> q, qd, qdd = minimum_jerk_move(np.zeros(1), np.ones(1), 2.0, np.array([0.0, 1.0, 2.0]))
    >>> q.ravel().tolist(), qd.ravel().tolist(), np.abs(qdd).ravel().tolist()  # half way at full speed
    ([0.0, 0.5, 1.0], [0.0, 0.9375, 0.0], [0.0, 0.0, 0.0])
    """
    x = np.clip(t / duration_s, 0.0, 1.0)[:, None]
    d = (q_to - q_from)[None, :]
    q = q_from + d * minimum_jerk(x)
    qd = d * 30 * x**2 * (1 - x) ** 2 / duration_s
    qdd = d * 60 * x * (1 - x) * (1 - 2 * x) / duration_s**2
    return q, qd, qdd


@dataclass(frozen=True)
class Feet:
    """The sole's rectangle (m) about its frame's origin, x forward, and the margins the checks keep."""

    length_m: float = 0.20
    width_m: float = 0.10
    # a plan's centre of mass and ZMP this far inside: with 2 cm, deformed robots (+-5 mm, +-10 mrad per joint)
    # rolled their soles on an edge and fell under physics in two of three 60 s TALOS plans; with 3 cm none of
    # three on TALOS or Unitree G1 did
    com_margin_m: float = 0.03

    def corners(self) -> np.ndarray:
        a, b = self.length_m / 2, self.width_m / 2
        return np.array([[a, b, 0.0], [a, -b, 0.0], [-a, b, 0.0], [-a, -b, 0.0]])


def centre_of_mass(robot, motion: Motion, base: str) -> np.ndarray:
    """(N, 3) the centre of mass in link ``base``'s frame at each sample (frozen joints at their value); the
    pelvis origin where the URDF has no inertials."""
    desc = robot.description
    names = tuple(motion.joint_names)
    if has_inertials(desc):
        f = inertia.centre_of_mass_function(desc, base, names, tuple(sorted(robot.spec.freeze.items())))
    else:
        f = pelvis_function(robot, base, names)
    return np.asarray(batch.mapped(f, motion.q.shape[0])(motion.q.T)).T


def has_inertials(description) -> bool:
    return any(m > 0 for m, _ in description.inertials.values())


@functools.lru_cache(maxsize=8)
def pelvis_function(robot, base: str, joint_names: tuple[str, ...]):
    """``q -> p``: the pelvis origin in link ``base``'s frame (what stands in for the centre of mass)."""
    q = cs.SX.sym("q", len(joint_names))
    values = {**robot.spec.freeze, **{j: q[k] for k, j in enumerate(joint_names)}}
    T = inertia.link_poses(robot.description, base, values, symbolic=True)[robot.spec.pelvis]
    return cs.Function("pelvis", [q], [T[0:3, 3]], ["q"], ["c"])


def signed_distance_inside(points_xy: np.ndarray, polygon_xy: np.ndarray) -> np.ndarray:
    """Signed distance (m) of points (N, 2) inside a convex polygon (K, 2, counter-clockwise): positive inside.

    >>> sq = np.array([[0.0, 0], [1, 0], [1, 1], [0, 1]])
    >>> signed_distance_inside(np.array([[0.5, 0.5], [2.0, 0.5]]), sq).round(6).tolist()
    [0.5, -1.0]
    """
    P = np.asarray(polygon_xy, float)
    edges = np.roll(P, -1, axis=0) - P
    normals = np.c_[edges[:, 1], -edges[:, 0]] / np.linalg.norm(edges, axis=1)[:, None]  # outward
    d = (np.asarray(points_xy)[:, None, :] - P[None]) @ normals.T  # (N, K, K): only the diagonal matters
    return -np.max(np.einsum("nkk->nk", d), axis=1)


def convex_hull(points: np.ndarray) -> np.ndarray:
    """The counter-clockwise convex hull (K, 2) of points (N, 2) (scipy's Qhull).

    >>> convex_hull(np.array([[0.0, 0], [1, 0], [1, 1], [0, 1], [0.5, 0.5]])).tolist()
    [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    """
    from scipy.spatial import ConvexHull

    points = np.asarray(points, float)
    return points[ConvexHull(points).vertices]  # 2-D: counter-clockwise


def zero_moment_point(com: np.ndarray, rate_hz: float) -> np.ndarray:
    """(N, 2) the zero-moment point of a point mass following ``com`` (N, 3) (m, in a frame whose z is up,
    sampled at ``rate_hz``) on the plane z = 0: ``c_xy - c_z c''_xy / (g + c''_z)``; the rate of angular momentum
    about the centre of mass is neglected (the cart-table model's assumption).

    >>> c = np.c_[np.zeros(5), np.zeros(5), np.full(5, 0.8)]
    >>> zero_moment_point(c, 100.0).tolist()[0]
    [0.0, 0.0]
    """
    dt = 1.0 / rate_hz
    acc = np.gradient(np.gradient(com, dt, axis=0), dt, axis=0)
    return com[:, :2] - com[:, 2:3] * acc[:, :2] / (inertia.GRAVITY_M_S2 + acc[:, 2:3])


def bodies_zero_moment_point(P: np.ndarray, masses: np.ndarray, rate_hz: float) -> np.ndarray:
    """(N, 2) the zero-moment point on the plane z = 0 of point masses ``masses`` (B,) following ``P`` (N, B, 3)
    (m, z up, sampled at ``rate_hz``): ``sum m_i (p_i,xy (g + p''_i,z) - p_i,z p''_i,xy) / sum m_i (g + p''_i,z)``.
    Each body's own motion counts (a fast swinging leg moves it by centimetres where one point mass at the
    centre of mass would not); the bodies' rotational inertia about their own centres is neglected.

    >>> P = np.zeros((5, 2, 3)); P[:, :, 2] = 0.8; P[:, 1, 0] = 0.1  # two masses at rest, 1 and 3 kg
    >>> bodies_zero_moment_point(P, np.array([1.0, 3.0]), 100.0).tolist()[0]
    [0.075, 0.0]
    """
    dt = 1.0 / rate_hz
    acc = np.gradient(np.gradient(P, dt, axis=0), dt, axis=0)
    w = masses[None, :] * (inertia.GRAVITY_M_S2 + acc[:, :, 2])  # (N, B)
    num = np.einsum("nb,nbk->nk", w, P[:, :, :2]) - np.einsum("b,nb,nbk->nk", masses, P[:, :, 2], acc[:, :, :2])
    return num / w.sum(axis=1)[:, None]


def body_positions(robot, motion: Motion, base: str) -> tuple[np.ndarray, np.ndarray]:
    """``(P (N, B, 3), masses (B,))``: each rigid body's centre of mass in link ``base``'s frame at each sample
    (frozen joints at their value); the URDF must have inertials."""
    f, masses = inertia.body_positions_function(robot.description, base, tuple(motion.joint_names),
                                                tuple(sorted(robot.spec.freeze.items())))
    n, B = motion.q.shape[0], masses.size
    P = np.asarray(batch.mapped(f, n)(motion.q.T))  # (3, B n): sample after sample
    return P.reshape(3, n, B).transpose(1, 2, 0), masses


def effort_shares(robot, motion: Motion) -> np.ndarray:
    """(N, n) each joint's torque as a share of its URDF ``<limit effort>`` in single support (0 in double
    support, where the legs share the load as the controller makes them, and where the URDF gives no effort or no
    inertials): the rigid bodies' masses with their accelerations by central differences at the motion's rate
    (:func:`poecal.geometry.inertia.joint_torques_function`)."""
    names = tuple(motion.joint_names)
    effort = robot.effort_limits(list(names))
    out = np.zeros(motion.q.shape)
    held = np.flatnonzero(np.isfinite(effort))
    if not held.size or not has_inertials(robot.description) or motion.q.shape[0] < 3:
        return out
    dt = 1.0 / motion.rate_hz
    qd = np.gradient(motion.q, dt, axis=0)
    qdd = np.gradient(qd, dt, axis=0)
    frozen = tuple(sorted(robot.spec.freeze.items()))
    for side, sole in (("left", robot.spec.left_foot), ("right", robot.spec.right_foot)):
        m = np.flatnonzero(np.asarray(motion.support) == side)
        if m.size:
            f = inertia.joint_torques_function(robot.description, sole, names, tuple(names[k] for k in held), frozen)
            tau = np.asarray(batch.mapped(f, m.size)(motion.q[m].T, qd[m].T, qdd[m].T)).T
            out[np.ix_(m, held)] = np.abs(tau) / effort[held]
    return out


def check(robot, motion: Motion, feet: Feet = Feet()) -> dict:
    """What a planned motion asks of the robot, measured on the nominal kinematics (see the module docstring):

    - ``limit_margin_min``: the smallest distance of a joint value to its limits (rad or m; negative: outside);
    - ``velocity_max``, ``acceleration_max``: the largest joint speed (rad/s) and acceleration (rad/s^2), by
      central differences at the motion's own rate;
    - ``velocity_urdf_share_max``: the largest joint speed as a share of its URDF ``<limit velocity>`` (0 where
      the URDF gives none; above 1: faster than the URDF allows);
    - ``swing_clearance_min_m``: in single support, the lowest corner of the swing sole above the support sole's
      ground plane; ``swing_height_max_m`` the highest;
    - ``double_support_offplane_max``: in double support, the largest height (m), roll or pitch (rad) of one sole
      in the other's frame (0: flat on one plane);
    - ``com_margin_min_m``: the smallest distance of the centre of mass inside the support polygon (the support
      sole's rectangle, both soles' hull in double support), ``feet.com_margin_m`` subtracted is what a plan keeps;
    - ``zmp_margin_min_m``: the same for the zero-moment point of the rigid bodies' masses,
      :func:`bodies_zero_moment_point` (of :func:`zero_moment_point` where the URDF has no inertials): balance
      under the motion's own accelerations;
    - ``pelvis_height_diff_min_m``: in single support, the smallest ``Z_support - Z_swing`` of paper eq. 1;
    - ``effort_share_max``: in single support, the largest joint torque as a share of its URDF ``<limit effort>``,
      the rigid bodies' masses with the motion's own accelerations
      (:func:`poecal.geometry.inertia.joint_torques_function`; 0 where the URDF gives no efforts or no inertials).
    """
    sup = robot.support.chains
    q = motion.q
    names = list(motion.joint_names)
    lim = robot.limits(names)
    lo = np.where(np.isfinite(lim[:, 0]), lim[:, 0], -np.inf)
    hi = np.where(np.isfinite(lim[:, 1]), lim[:, 1], np.inf)
    margin = float(np.min(np.minimum(q - lo, hi - q)))
    dt = np.diff(motion.time_s)
    v = np.diff(q, axis=0) / dt[:, None]
    a = np.diff(v, axis=0) / (0.5 * (dt[1:] + dt[:-1]))[:, None]
    feet_of = {"left": robot.spec.left_foot, "right": robot.spec.right_foot}
    T = {}  # sole -> pelvis of each leg
    for side in ("left", "right"):
        T[side] = sup[side].fk(motion.select(sup[side].joint_names))
    clearance, height_diff, offplane, swing_top = np.inf, np.inf, 0.0, -np.inf
    com_margin = zmp_margin = np.inf
    support = motion.support
    corners = np.c_[feet.corners(), np.ones(4)]
    rect = convex_hull(feet.corners()[:, :2])
    com, zmp = {}, {}
    for side in ("left", "right"):  # over the whole motion (the ZMP differentiates across phase boundaries)
        com[side] = centre_of_mass(robot, motion, feet_of[side])
        if has_inertials(robot.description):  # every body's own acceleration, not only the centre of mass's
            zmp[side] = bodies_zero_moment_point(*body_positions(robot, motion, feet_of[side]), motion.rate_hz)
        else:
            zmp[side] = zero_moment_point(com[side], motion.rate_hz)
    for side, other in (("left", "right"), ("right", "left")):
        m = support == side
        if not m.any():
            continue
        T_so = T[side][m] @ np.linalg.inv(T[other][m])  # the other sole in the support sole's frame
        z = np.einsum("nij,kj->nki", T_so, corners)[:, :, 2]
        clearance = min(clearance, float(z.min()))
        swing_top = max(swing_top, float(z.max()))
        height_diff = min(height_diff, float(np.min(T[side][m][:, 2, 3] - T[other][m][:, 2, 3])))
        com_margin = min(com_margin, float(signed_distance_inside(com[side][m, :2], rect).min()))
        zmp_margin = min(zmp_margin, float(signed_distance_inside(zmp[side][m], rect).min()))
    m = support == "double"
    if m.any():
        T_lr = T["left"][m] @ np.linalg.inv(T["right"][m])  # right sole in the left sole's frame
        roll = np.arctan2(T_lr[:, 2, 1], T_lr[:, 2, 2])
        pitch = np.arcsin(np.clip(-T_lr[:, 2, 0], -1, 1))
        offplane = float(np.max(np.abs(np.c_[T_lr[:, 2, 3], roll, pitch])))
        c, zp = com["left"][m], zmp["left"][m]
        for k in range(c.shape[0]):
            hull = convex_hull(np.vstack([feet.corners()[:, :2], (T_lr[k] @ corners.T).T[:, :2]]))
            com_margin = min(com_margin, float(signed_distance_inside(c[k:k + 1, :2], hull)[0]))
            zmp_margin = min(zmp_margin, float(signed_distance_inside(zp[k:k + 1], hull)[0]))
    v_urdf = robot.velocity_limits(names)
    share = np.abs(v).max(axis=0, initial=0.0) / np.where(np.isfinite(v_urdf), v_urdf, np.inf)
    effort_share = effort_shares(robot, motion).max(initial=0.0)
    return {"limit_margin_min": margin, "velocity_max": float(np.abs(v).max()),
            "velocity_urdf_share_max": float(share.max(initial=0.0)),
            "acceleration_max": float(np.abs(a).max()) if a.size else 0.0,
            "swing_clearance_min_m": clearance, "swing_height_max_m": swing_top,
            "double_support_offplane_max": offplane,
            "com_margin_min_m": com_margin, "zmp_margin_min_m": zmp_margin,
            "pelvis_height_diff_min_m": height_diff, "effort_share_max": float(effort_share)}
