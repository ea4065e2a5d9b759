"""Joint angles at camera times (paper eq. 2-3): local cubic interpolation or Gaussian kernel smoothing, never
extrapolated.

``clock_offset_s`` is the camera clock's lag: a frame stamped ``t`` on the camera clock was taken at
``t + clock_offset_s`` on the joint clock. Frames outside the joint log, or inside a gap of the joint log
(consecutive samples further apart than ``max_gap_s``, default 5 median periods), are dropped and counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import InputError, option
from ..options import INTERPOLATIONS
from .data import JointLog

__all__ = ["MAX_KERNEL_SAMPLES", "Synced", "stencil_slopes", "cubic", "kernel", "at_times", "synchronise"]

#: The kernel's reach (+-4 bandwidths) in joint samples at most: beyond it the smoothing removes the motion itself,
#: and the work and memory per camera frame grow with it (an hour at 1e6 s would ask for terabytes).
MAX_KERNEL_SAMPLES = 4000



@dataclass(frozen=True, eq=False)
class Synced:
    """Joint angles ``q`` (M, n) at the kept camera frames ``frame`` (indices into the camera log)."""

    frame: np.ndarray
    time_s: np.ndarray  # camera clock
    q: np.ndarray
    dropped_outside: int
    dropped_gap: int


def stencil_slopes(t: np.ndarray, q: np.ndarray, knots: np.ndarray) -> np.ndarray:
    """dq/dt (K, n) at the samples ``t[knots]``: the derivative of the polynomial through the five samples
    around each (one-sided at the ends, fewer when the log is that short), exact for quartics.

    >>> t = np.array([0.0, 0.1, 0.3, 0.4, 0.7, 0.8])
    >>> np.round(stencil_slopes(t, np.c_[t**4], np.array([0, 2, 5]))[:, 0], 12) + 0.0
    array([0.   , 0.108, 2.048])
    """
    N, m = t.size, min(5, t.size)
    lo = np.clip(knots - m // 2, 0, N - m)
    x = t[lo[:, None] + np.arange(m)[None, :]]  # (K, m)
    c = knots - lo  # the knot's place in its stencil
    xc = t[knots]
    w = np.zeros_like(x)
    for k in range(m):
        others = [j for j in range(m) if j != k]
        # L_k'(x_c) for k != c: prod_{j != k, c} (x_c - x_j) / prod_{j != k} (x_k - x_j)
        num = np.ones(x.shape[0])
        for j in others:
            num = num * np.where(j == c, 1.0, xc - x[:, j])
        den = np.prod([x[:, k] - x[:, j] for j in others], axis=0)
        w[:, k] = num / den
    own = np.zeros(x.shape[0])  # L_c'(x_c) = sum_{j != c} 1 / (x_c - x_j)
    for j in range(m):
        own = own + np.where(j == c, 0.0, 1.0 / np.where(j == c, 1.0, xc - x[:, j]))
    w[np.arange(x.shape[0]), c] = own
    return np.einsum("km,kmn->kn", w, q[lo[:, None] + np.arange(m)[None, :]])


def cubic(t: np.ndarray, q: np.ndarray, t_query: np.ndarray) -> np.ndarray:
    """Piecewise cubic Hermite interpolation with fourth-order slopes (C1; for clean encoders): exact at the
    samples and for cubics, with a spline's error order (``h^4 max|q''''| / 384``), and local, so that each
    query costs the same however long the log. NaN outside the log.

    >>> t = np.linspace(0, 1, 11); q = np.c_[t**3]
    >>> float(np.round(cubic(t, q, np.array([0.55]))[0, 0], 12))
    0.166375
    """
    t, q, tq = np.asarray(t, float), np.asarray(q, float), np.asarray(t_query, float)
    out = np.full((tq.size, q.shape[1]), np.nan)
    inside = (tq >= t[0]) & (tq <= t[-1])
    if not inside.any():
        return out
    x = tq[inside]
    i = np.clip(np.searchsorted(t, x, side="right") - 1, 0, t.size - 2)
    knots, where = np.unique(np.r_[i, i + 1], return_inverse=True)
    slopes = stencil_slopes(t, q, knots)
    m0, m1 = slopes[where[: i.size]], slopes[where[i.size:]]
    h = (t[i + 1] - t[i])[:, None]
    s = ((x - t[i]) / h[:, 0])[:, None]
    s2, s3 = s * s, s * s * s
    out[inside] = ((2 * s3 - 3 * s2 + 1) * q[i] + (s3 - 2 * s2 + s) * h * m0
                   + (-2 * s3 + 3 * s2) * q[i + 1] + (s3 - s2) * h * m1)
    return out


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
    window = 8 * bandwidth_s / dt  # samples within +-4 bandwidths: the work and memory per query
    if not window <= MAX_KERNEL_SAMPLES:
        raise InputError(f"{option('bandwidth_s')} {bandwidth_s:g} s spans {window:.3g} joint samples of "
                         f"{dt * 1e3:.3g} ms (limit {MAX_KERNEL_SAMPLES}): kernel smoothing is for encoder noise, a "
                         f"few joint periods (default two, {2 * dt:.3g} s); give at most "
                         f"{MAX_KERNEL_SAMPLES * dt / 8:.3g} s")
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
    raise InputError(f"unknown interpolation {method!r}; use one of {', '.join(INTERPOLATIONS)}")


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
