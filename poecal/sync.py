"""Joint angles at camera times (paper eq. 2-3): cubic spline or Gaussian kernel smoothing, never extrapolated.

``clock_offset_s`` is the camera clock's lag: a frame stamped ``t`` on the camera clock was taken at
``t + clock_offset_s`` on the joint clock. Frames outside the joint log, or inside a gap of the joint log
(consecutive samples further apart than ``max_gap_s``, default 5 median periods), are dropped and counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from .data import JointLog
from .errors import InputError


@dataclass(frozen=True, eq=False)
class Synced:
    """Joint angles ``q`` (M, n) at the kept camera frames ``frame`` (indices into the camera log)."""

    frame: np.ndarray
    time_s: np.ndarray  # camera clock
    q: np.ndarray
    dropped_outside: int
    dropped_gap: int


def cubic(t: np.ndarray, q: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Not-a-knot cubic spline through the samples (C2; for clean encoders).

    >>> t = np.linspace(0, 1, 11); q = np.c_[t**3]
    >>> float(np.round(cubic(t, q, np.array([0.55]))[0, 0], 12))
    0.166375
    """
    return CubicSpline(t, q, axis=0, extrapolate=False)(t_query)


def kernel(t: np.ndarray, q: np.ndarray, t_query: np.ndarray, bandwidth_s: float) -> np.ndarray:
    """Gaussian local-linear kernel smoothing (for noisy encoders): no overshoot, no lag on slopes, and no
    boundary bias for linear trends. Weights are truncated at 4 bandwidths.

    >>> t = np.linspace(0, 1, 201); q = np.c_[2 * t + 1]
    >>> float(np.round(kernel(t, q, np.array([0.0, 0.5]), 0.02)[1, 0], 12))
    2.0
    """
    if bandwidth_s <= 0:
        raise InputError(f"kernel bandwidth must be positive, got {bandwidth_s} s")
    dt = np.median(np.diff(t))
    half = int(np.ceil(4 * bandwidth_s / dt)) + 1
    centre = np.searchsorted(t, t_query)
    idx = np.clip(centre[:, None] + np.arange(-half, half + 1)[None, :], 0, t.size - 1)  # (M, K)
    dtq = t[idx] - t_query[:, None]
    w = np.exp(-0.5 * (dtq / bandwidth_s) ** 2) * (np.abs(dtq) <= 4 * bandwidth_s)
    # clipped duplicates at the ends would count twice: keep each sample once
    dup = np.zeros_like(w, dtype=bool)
    dup[:, 1:] = idx[:, 1:] == idx[:, :-1]
    w[dup] = 0.0
    s0, s1, s2 = w.sum(1), (w * dtq).sum(1), (w * dtq**2).sum(1)
    qs = q[idx]  # (M, K, n)
    t0 = np.einsum("mk,mkn->mn", w, qs)
    t1 = np.einsum("mk,mkn->mn", w * dtq, qs)
    det = s0 * s2 - s1**2
    return (s2[:, None] * t0 - s1[:, None] * t1) / det[:, None]


def _bandwidth(time_s: np.ndarray, bandwidth_s: float | None) -> float:
    """The kernel bandwidth: as given, else two joint periods."""
    return bandwidth_s if bandwidth_s is not None else 2 * float(np.median(np.diff(time_s)))


def at_times(joints: JointLog, t_query: np.ndarray, method: str = "cubic",
             bandwidth_s: float | None = None) -> np.ndarray:
    """Joint angles (M, n) at joint-clock times ``t_query`` by ``method``; the kernel's bandwidth defaults to
    two joint periods."""
    if method == "cubic":
        return cubic(joints.time_s, joints.q, t_query)
    if method == "kernel":
        return kernel(joints.time_s, joints.q, t_query, _bandwidth(joints.time_s, bandwidth_s))
    raise InputError(f"unknown interpolation {method!r}; use 'cubic' or 'kernel'")


def synchronise(
    joints: JointLog,
    camera_time_s: np.ndarray,
    method: str = "cubic",
    bandwidth_s: float | None = None,
    clock_offset_s: float = 0.0,
    max_gap_s: float | None = None,
) -> Synced:
    """Joint angles at the camera frames that lie inside the joint log and not in a gap of it."""
    t = joints.time_s
    period = float(np.median(np.diff(t)))
    max_gap = 5 * period if max_gap_s is None else max_gap_s
    tq = np.asarray(camera_time_s, float) + clock_offset_s
    inside = (tq >= t[0]) & (tq <= t[-1])
    j = np.clip(np.searchsorted(t, tq, side="right"), 1, t.size - 1)
    in_gap = inside & (t[j] - t[j - 1] > max_gap)
    if method == "kernel":  # the kernel reaches 4 bandwidths: no gap may lie inside that window either
        bw = _bandwidth(t, bandwidth_s)
        gaps = np.flatnonzero(np.diff(t) > max_gap)
        for g in gaps:
            in_gap |= inside & (tq > t[g] - 4 * bw) & (tq < t[g + 1] + 4 * bw)
    keep = inside & ~in_gap
    frames = np.flatnonzero(keep)
    q = at_times(joints, tq[frames], method, bandwidth_s)
    return Synced(frames, np.asarray(camera_time_s, float)[frames], q, int((~inside).sum()), int(in_gap.sum()))
