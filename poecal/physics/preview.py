"""A centre-of-mass path the robot can follow: ZMP preview control of the cart-table model (Kajita et al. 2003).

The centre of mass at a constant height ``z_c`` with horizontal state ``x = (c, c', c'')`` and the jerk as input
is the discrete system ``x+ = A x + B u``; its zero-moment point is ``p = C x = c - z_c / g c''``. The control
minimising ``sum Q (p - p_ref)^2 + R u^2`` with the reference known ``N`` samples ahead is
``u_k = -K x_k + sum_j f_j p_ref(k + j)`` with ``K`` from the discrete Riccati equation and the preview gains
``f_j = (R + B^T P B)^-1 B^T ((A - B K)^T)^(j-1) C^T Q``. A walk's ZMP reference (the support sole's centre in
single support, moving between the soles in double support) then gives a centre-of-mass path whose ZMP stays
with it, which is what keeps a position-controlled humanoid on its feet.

>>> t = np.arange(0, 4, 0.01)
>>> ref = np.where(t < 1.5, 0.0, 0.1)[:, None]  # the ZMP steps 10 cm sideways at 1.5 s
>>> com, zmp = com_path(ref, 0.01, 0.8)
>>> bool(abs(zmp[-1, 0] - 0.1) < 1e-3 and abs(com[-1, 0] - 0.1) < 1e-3 and com[100, 0] > 0.0)  # starts early
True
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.inertia import GRAVITY_M_S2

__all__ = ["PREVIEW_TAIL", "PreviewGains", "preview_gains", "com_path", "support_share", "zmp_reference"]


@dataclass(frozen=True, eq=False)
class PreviewGains:
    """The cart-table model at one height and sample time and its preview controller."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    K: np.ndarray  # state feedback (3,)
    f: np.ndarray  # preview gains (N,)


#: The preview looks ahead until its gains have decayed to this share of the first: cut at a fixed 1.6 s, they
#: summed to 0.990 of the feedback's, so the centre of mass walked 1 % slower than the steps (on a 60 s straight
#: TALOS walk it fell 96 mm behind the feet, the legs straightening until the robot fell).
PREVIEW_TAIL = 1e-7


def preview_gains(dt_s: float, z_c_m: float, horizon_s: float | None = None, q: float = 1.0, r: float = 1e-6
                  ) -> PreviewGains:
    """The preview controller of the cart-table model (module docstring) at sample time ``dt_s`` and height
    ``z_c_m``, looking ``horizon_s`` ahead (default: until the gains fall below :data:`PREVIEW_TAIL` of the first,
    at most 20 s; then they sum to the state feedback's position gain, and a reference moving at a constant
    speed is followed at that speed)."""
    import scipy.linalg

    A = np.array([[1.0, dt_s, dt_s**2 / 2], [0.0, 1.0, dt_s], [0.0, 0.0, 1.0]])
    B = np.array([[dt_s**3 / 6], [dt_s**2 / 2], [dt_s]])
    C = np.array([[1.0, 0.0, -z_c_m / GRAVITY_M_S2]])
    P = scipy.linalg.solve_discrete_are(A, B, q * C.T @ C, np.array([[r]]))
    s = r + float((B.T @ P @ B)[0, 0])
    K = (B.T @ P @ A)[0] / s
    Ac = A - B @ K[None, :]
    f, X = [], C.T * q
    n_max = max(1, int(round((20.0 if horizon_s is None else horizon_s) / dt_s)))
    for _ in range(n_max):
        f.append(float((B.T @ X)[0, 0]) / s)
        X = Ac.T @ X
        if horizon_s is None and len(f) > 1 and abs(f[-1]) < PREVIEW_TAIL * abs(f[0]):
            break
    return PreviewGains(A, B, C, K, np.array(f))


def com_path(zmp_ref: np.ndarray, dt_s: float, z_c_m: float, start: np.ndarray | None = None,
             horizon_s: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """``(com, zmp)`` (N, k): the preview-controlled centre of mass (each of the k horizontal axes apart) for the
    ZMP reference ``zmp_ref`` (N, k) sampled every ``dt_s``, starting at rest over ``start`` (default: the
    reference's first sample), and the ZMP it produces; the reference is held at its last value beyond its
    end."""
    g = preview_gains(dt_s, z_c_m, horizon_s)
    ref = np.asarray(zmp_ref, float)
    n, k = ref.shape
    N = g.f.size
    padded = np.vstack([ref, np.repeat(ref[-1:], N + 1, axis=0)])
    windows = np.lib.stride_tricks.sliding_window_view(padded[1:], N, axis=0)[:n]  # (n, k, N): ref(i+1 .. i+N)
    preview = np.einsum("nkj,j->nk", windows, g.f)
    x = np.zeros((3, k))
    x[0] = ref[0] if start is None else np.asarray(start, float)
    com, zmp = np.empty((n, k)), np.empty((n, k))
    for i in range(n):
        com[i], zmp[i] = x[0], (g.C @ x)[0]
        u = -(g.K @ x) + preview[i]
        x = g.A @ x + g.B @ u[None, :]
    return com, zmp


def support_share(stance: np.ndarray) -> np.ndarray:
    """(N,) the left sole's share of the support: 1 in left single support, 0 in right, moving linearly
    through double support from the sole that supported last (at the start, a half) to the next one.

    >>> support_share(np.array(["double", "double", "left", "left", "double", "right"])).round(3).tolist()
    [0.667, 0.833, 1.0, 1.0, 0.5, 0.0]
    """
    stance = np.asarray(stance)
    w = np.where(stance == "left", 1.0, 0.0)
    n = stance.size
    last, i = 0.5, 0
    while i < n:
        if stance[i] != "double":
            last = w[i]
            i += 1
            continue
        j = i
        while j < n and stance[j] == "double":
            j += 1
        nxt = w[j] if j < n else 0.5
        a = np.linspace(0.0, 1.0, j - i + 2)[1:-1]
        w[i:j] = last + a * (nxt - last)
        i = j
    return w


def zmp_reference(stance: np.ndarray, left_xy: np.ndarray, right_xy: np.ndarray) -> np.ndarray:
    """The ZMP a walk should have (N, 2): the support sole's origin in single support, moving linearly from the
    sole that supported last (at the start, the middle of the feet) to the next one through double support;
    ``stance`` is ``left``, ``right`` or ``double`` per sample, ``*_xy`` the soles' positions (N, 2).

    >>> st = np.array(["double", "double", "left", "left", "double", "right"])
    >>> L, R = np.tile([0.0, 0.1], (6, 1)), np.tile([0.0, -0.1], (6, 1))
    >>> zmp_reference(st, L, R)[:, 1].round(3).tolist()
    [0.033, 0.067, 0.1, 0.1, 0.0, -0.1]
    """
    w = support_share(stance)[:, None]
    return w * np.asarray(left_xy, float) + (1 - w) * np.asarray(right_xy, float)
