"""Joint trajectories of a plan: the excitation basis, rest-to-rest minimum-jerk moves within the speed and
acceleration bounds, and what a sampled trajectory keeps between its samples.
"""

from __future__ import annotations

import numpy as np

from ..geometry.robot import Robot
from .options import PlanOptions

__all__ = ['sample_times', 'basis', 'MIN_JERK_PEAKS', 'move_duration', 'speed_bounds', 'speed', 'sampled_rate_margin', 'linear_excess']


def sample_times(duration_s: float, rate_hz: float) -> np.ndarray:
    n = max(2, int(round(duration_s * rate_hz)))
    return np.arange(n) / rate_hz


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


def linear_excess(robot: Robot, q: np.ndarray, options: PlanOptions) -> float:
    """How far the trajectory ``q`` (full joint vectors at ``rate_hz``) breaks its joint limits with
    ``limit_margin_rad`` (rad), its speed bounds (rad/s) or its acceleration bound (rad/s^2) as the checks of
    :func:`poecal.walking.motion.check` measure them (differences at the motion's rate); 0 if it keeps them all."""
    lim = robot.limits(robot.joint_names)
    lo = np.where(np.isfinite(lim[:, 0]), lim[:, 0] + options.limit_margin_rad, -np.inf)
    hi = np.where(np.isfinite(lim[:, 1]), lim[:, 1] - options.limit_margin_rad, np.inf)
    v = np.diff(q, axis=0) * options.rate_hz
    a = np.diff(v, axis=0) * options.rate_hz
    return float(max(np.max(lo - q, initial=0.0), np.max(q - hi, initial=0.0),
                     np.max(np.abs(v) - speed_bounds(robot, robot.joint_names, options), initial=0.0),
                     np.max(np.abs(a) - options.acceleration_rad_s2, initial=0.0)))
