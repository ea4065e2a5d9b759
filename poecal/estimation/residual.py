"""Pose residuals as plain symbolic functions, and their Jacobians (CasADi AD and the paper's closed form).

Relative pose (paper eq. 11, 23): ``r = log(dg_a dg_n^-1)`` with the measured camera increment ``dg_a`` and the
predicted one ``dg_n = g(q_a)^-1 g(q_b)``. Absolute pose (eq. 9-10): ``r = log(g_a g_n(q)^-1)``.

Numeric evaluation over many pairs goes through one cached ``casadi.Function`` per chain, evaluated with
``Function.map`` (no Python loop over pairs).
"""

from __future__ import annotations

import functools

import casadi as cs
import numpy as np

from ..geometry import batch, lie
from ..geometry.chain import Chain

__all__ = ["relative_residual", "absolute_residual", "anchored_residual", "paper_A", "paper_B", "paper_jacobian",
           "paper_residual_jacobian", "relative_function", "relative_value_function", "paper_function", "evaluate",
           "relative_residuals", "absolute_function", "absolute_residuals", "anchored_function", "anchored_residuals",
           "weights", "tracker_tool", "point_residual", "tracked_pose_residual"]

# ----------------------------------------------------------------------------------------------------------------
# symbolic residuals


def relative_residual(chain: Chain, q_a, q_b, dg_meas, p):
    """``log(dg_meas dg_n^-1)`` in se(3) (6-vector, (omega, v)); dg_n = g(q_a)^-1 g(q_b)."""
    dg_n = chain.relative_pose_sym(q_a, q_b, p)
    return lie.log(dg_meas @ lie.inverse(dg_n))


def absolute_residual(chain: Chain, q, g_meas, p):
    """``log(g_meas g_n(q)^-1)`` (paper eq. 10), for chains with a truly fixed base (arms on a table)."""
    return lie.log(g_meas @ lie.inverse(chain.fk_sym(q, p)))


def anchored_residual(chain: Chain, q, T_meas, A, delta, p):
    """``log((A e^[delta] g(q))^-1 T_meas)``: a frame's measured pose ``T_meas`` in a frame whose pose ``A``
    relative to the chain's base is unknown (one support phase's sole, a tracker's frame), with ``delta`` the
    right perturbation of ``A``. In the tool's body frame, so that pose noise ``T e^[e]`` gives r = e exactly."""
    return lie.log(lie.inverse(A @ lie.exp(delta) @ chain.fk_sym(q, p)) @ T_meas)


# ----------------------------------------------------------------------------------------------------------------
# the paper's closed-form Jacobian (eq. 16-21)

_A = (1 / 2, 0.0, -1 / 720, 1 / 20160, -1 / 1209600)  # (4 - t sin t - 4 cos t) / (2 t^2)
_B = (1 / 6, 0.0, -1 / 5040, 1 / 181440, -1 / 13305600)  # (4 t - 5 sin t + t cos t) / (2 t^3)
_C = (1 / 24, -1 / 360, 1 / 13440, -1 / 907200, 1 / 95800320)  # (2 - t sin t - 2 cos t) / (2 t^4)
_D = (1 / 120, -1 / 2520, 1 / 120960, -1 / 9979200, 1 / 1245404160)  # (2 t - 3 sin t + t cos t) / (2 t^5)


def _paper_coefficients(theta2):
    c = lie.coefficient
    return (
        c(theta2, lambda t: (4 - t * cs.sin(t) - 4 * cs.cos(t)) / (2 * t**2), _A),
        c(theta2, lambda t: (4 * t - 5 * cs.sin(t) + t * cs.cos(t)) / (2 * t**3), _B),
        c(theta2, lambda t: (2 - t * cs.sin(t) - 2 * cs.cos(t)) / (2 * t**4), _C),
        c(theta2, lambda t: (2 * t - 3 * cs.sin(t) + t * cs.cos(t)) / (2 * t**5), _D),
    )


def paper_A(xi):
    """The paper's ``A_i`` (eq. 17): ``[d(e^[xi]) e^-[xi]]^v = A dxi``, a polynomial in Omega = ad_xi.

    Written as printed, with theta = |omega|. Where omega = 0 (the nominal of most links) the printed
    coefficients are 0/0; their limits are used (Taylor series below theta^2 = 0.05, as in :mod:`poecal.geometry.lie`).
    It equals the SE(3) left Jacobian :func:`poecal.geometry.lie.jac_left` (tested to 1e-13).
    """
    theta2 = cs.dot(xi[0:3], xi[0:3])
    a1, a2, a3, a4 = _paper_coefficients(theta2)
    W = lie.ad(xi)
    W2 = W @ W
    return cs.SX.eye(6) + a1 * W + a2 * W2 + a3 * (W2 @ W) + a4 * (W2 @ W2)


def paper_B(xi):
    """The paper's ``B_i`` (eq. 18): ``[d(e^-[xi]) e^[xi]]^v = B dxi``.

    Misprint in eq. 18: the printed identity term is ``+I_6``; differentiating ``e^-[xi] e^[xi] = I`` gives
    ``d(e^-[xi]) e^[xi] = -e^-[xi] d(e^[xi])``, i.e. ``B = -J_r(xi) = -J_l(-xi)``, whose identity term is ``-I_6``
    (the four Omega terms are as printed). The AD cross-check fails with the printed sign.
    """
    theta2 = cs.dot(xi[0:3], xi[0:3])
    a1, a2, a3, a4 = _paper_coefficients(theta2)
    W = lie.ad(xi)
    W2 = W @ W
    return -cs.SX.eye(6) + a1 * W - a2 * W2 + a3 * (W2 @ W) - a4 * (W2 @ W2)


def paper_jacobian(chain: Chain, q_a, q_b, p):
    """``[d(dg) dg^-1]^v = sum_i (X_i A_i + Y_i B_i) dxi_i`` (paper eq. 16), 6 x P symbolic.

    ``X_i = Ad(g(q_a)^-1 T_{i-1}(q_b))`` and ``Y_i = Ad(T'_i(q_a))`` with ``T'_i = g^-1 T_{i-1} e^[xi_i]``.
    Eq. 16/19/20 print ``T_i`` and ``T'_{i+1}``; the expansion the paper gives just before (eq. 15, whose
    link-2 terms use ``T_1`` and ``T'_2``) and the AD cross-check both require ``T_{i-1}`` and ``T'_i``: the
    prefix that ends just before ``e^[xi_i]``, not after it. Links made of several factors, and factors
    ``e^-[xi]`` (a URDF joint traversed upward), follow the same rule per factor, with A and B swapped for
    the negated twist.

    This is the derivative of the *predicted* increment. The derivative of the residual
    ``r = log(dg_a dg_n^-1)`` is ``-J_r^-1(r) @ paper_jacobian`` (see :func:`paper_residual_jacobian`); the
    paper's eq. 24 uses ``-J_r^-1(r) ~ -I`` (small residuals).
    """
    P = chain.n_params
    g_a_inv = lie.inverse(chain.fk_sym(q_a, p))
    J = cs.SX.zeros(6, P)
    prefix_a = cs.SX.eye(4)
    prefix_b = cs.SX.eye(4)
    for i in range(chain.n_joints + 1):
        for b, s in chain.links[i]:
            xi = p[6 * b : 6 * b + 6]
            E = lie.exp(s * xi)
            fwd, bwd = (paper_A(xi), paper_B(xi)) if s > 0 else (paper_B(xi), paper_A(xi))
            X = lie.adjoint(g_a_inv @ prefix_b)
            Y = lie.adjoint(g_a_inv @ prefix_a @ E)
            J[:, 6 * b : 6 * b + 6] += X @ fwd + Y @ bwd
            prefix_a = prefix_a @ E
            prefix_b = prefix_b @ E
        if i < chain.n_joints:
            prefix_a = prefix_a @ chain.joint_sym(i, q_a[i])
            prefix_b = prefix_b @ chain.joint_sym(i, q_b[i])
    return J


def paper_residual_jacobian(chain: Chain, q_a, q_b, dg_meas, p):
    """Closed-form ``dr/dp`` of the relative residual: ``-J_r^-1(r) sum_i (X_i A_i + Y_i B_i)``."""
    r = relative_residual(chain, q_a, q_b, dg_meas, p)
    return -lie.jac_right_inv(r) @ paper_jacobian(chain, q_a, q_b, p)


# ----------------------------------------------------------------------------------------------------------------
# cached numeric functions


def _symbols(chain: Chain):
    n, P = chain.n_joints, chain.n_params
    return cs.SX.sym("q_a", n), cs.SX.sym("q_b", n), cs.SX.sym("dg", 4, 4), cs.SX.sym("p", P)


@functools.lru_cache(maxsize=64)
def relative_function(chain: Chain) -> cs.Function:
    """``(q_a, q_b, dg, p) -> (r[6], J[6xP])``, J by CasADi AD; built once per chain."""
    qa, qb, dg, p = _symbols(chain)
    r = relative_residual(chain, qa, qb, dg, p)
    return cs.Function(
        "relative_residual", [qa, qb, dg, p], [r, cs.jacobian(r, p)], ["q_a", "q_b", "dg", "p"], ["r", "J"]
    )


@functools.lru_cache(maxsize=64)
def relative_value_function(chain: Chain) -> cs.Function:
    """``(q_a, q_b, dg, p) -> r[6]`` without the Jacobian (evaluation, line searches); built once per chain."""
    qa, qb, dg, p = _symbols(chain)
    return cs.Function("relative_residual_value", [qa, qb, dg, p], [relative_residual(chain, qa, qb, dg, p)],
                       ["q_a", "q_b", "dg", "p"], ["r"])


@functools.lru_cache(maxsize=64)
def paper_function(chain: Chain) -> cs.Function:
    """``(q_a, q_b, dg, p) -> (J_dg[6xP], J_r[6xP])`` in the paper's closed form; built once per chain."""
    qa, qb, dg, p = _symbols(chain)
    return cs.Function(
        "paper_jacobian",
        [qa, qb, dg, p],
        [paper_jacobian(chain, qa, qb, p), paper_residual_jacobian(chain, qa, qb, dg, p)],
        ["q_a", "q_b", "dg", "p"],
        ["J_dg", "J_r"],
    )


def evaluate(f: cs.Function, q_a, q_b, dg, p) -> list[np.ndarray]:
    """Evaluate a per-pair function over N pairs in one mapped call; outputs stacked as (N, rows, cols)."""
    q_a, q_b = np.atleast_2d(q_a), np.atleast_2d(q_b)
    dg = np.asarray(dg, float).reshape(-1, 4, 4)
    n = q_a.shape[0]
    if q_b.shape != q_a.shape or dg.shape[0] != n:
        raise ValueError(f"pairs disagree in count: q_a {q_a.shape}, q_b {q_b.shape}, dg {dg.shape}")
    outs = batch.mapped(f, n)(q_a.T, q_b.T, batch.stack_poses(dg), np.asarray(p, float))
    outs = outs if isinstance(outs, (list, tuple)) else [outs]
    result = []
    for o, size in zip(outs, [f.size_out(i) for i in range(f.n_out())]):
        rows, cols = size
        result.append(np.asarray(o).reshape(rows, n, cols).transpose(1, 0, 2))
    return result


def relative_residuals(chain: Chain, q_a, q_b, dg, p, jacobian: bool = True):
    """Residuals (N, 6) and, if asked, AD Jacobians (N, 6, P) of N relative-pose pairs."""
    if not jacobian:
        return evaluate(relative_value_function(chain), q_a, q_b, dg, p)[0][:, :, 0]
    r, J = evaluate(relative_function(chain), q_a, q_b, dg, p)
    return r[:, :, 0], J


@functools.lru_cache(maxsize=64)
def absolute_function(chain: Chain) -> cs.Function:
    """``(q, g, p) -> (r[6], J[6xP])`` for absolute poses (eq. 10); built once per chain."""
    q, g, p = cs.SX.sym("q", chain.n_joints), cs.SX.sym("g", 4, 4), cs.SX.sym("p", chain.n_params)
    r = absolute_residual(chain, q, g, p)
    return cs.Function("absolute_residual", [q, g, p], [r, cs.jacobian(r, p)], ["q", "g", "p"], ["r", "J"])


def absolute_residuals(chain: Chain, q, g, p):
    """Residuals (N, 6) and Jacobians (N, 6, P) of N absolute poses ``g`` (N, 4, 4) at ``q`` (N, n)."""
    q = np.atleast_2d(q)
    g = np.asarray(g, float).reshape(-1, 4, 4)
    n = q.shape[0]
    r, J = batch.mapped(absolute_function(chain), n)(q.T, batch.stack_poses(g), np.asarray(p, float))
    P = chain.n_params
    return np.asarray(r).T, np.asarray(J).reshape(6, n, P).transpose(1, 0, 2)


@functools.lru_cache(maxsize=64)
def anchored_function(chain: Chain, with_params: bool = True) -> cs.Function:
    """``(q, T, A, p) -> (r[6], J_A[6x6], J_p[6xP])`` of :func:`anchored_residual` at ``delta = 0``, J_A with
    respect to the anchor's right perturbation; without ``with_params`` J_p is left out (the anchors' own
    fit); built once per chain."""
    q, T, A = cs.SX.sym("q", chain.n_joints), cs.SX.sym("T", 4, 4), cs.SX.sym("A", 4, 4)
    p, d = cs.SX.sym("p", chain.n_params), cs.SX.sym("delta", 6)
    r = anchored_residual(chain, q, T, A, d, p)
    outs = [r, cs.jacobian(r, d)] + ([cs.jacobian(r, p)] if with_params else [])
    f = cs.Function("anchored_residual_d", [q, T, A, p, d], outs)
    at_zero = [q, T, A, p]
    return cs.Function("anchored_residual" if with_params else "anchored_residual_value", at_zero,
                       f(*at_zero, cs.DM.zeros(6)), ["q", "T", "A", "p"], ["r", "J_A", "J_p"][: len(outs)])


def anchored_residuals(chain: Chain, q, T, A, p, jacobian: bool = True):
    """Residuals (N, 6), anchor Jacobians (N, 6, 6) and, if asked, parameter Jacobians (N, 6, P) of N frames
    with measured poses ``T`` (N, 4, 4) relative to anchors ``A`` (N, 4, 4, one per frame)."""
    q = np.atleast_2d(q)
    n = q.shape[0]
    f = anchored_function(chain, jacobian)
    outs = batch.mapped(f, n)(q.T, batch.stack_poses(T), batch.stack_poses(A), np.asarray(p, float))
    r = np.asarray(outs[0]).T
    J_A = np.asarray(outs[1]).reshape(6, n, 6).transpose(1, 0, 2)
    if not jacobian:
        return r, J_A, None
    return r, J_A, np.asarray(outs[2]).reshape(6, n, chain.n_params).transpose(1, 0, 2)


def weights(sigma_rot_rad: float, sigma_trans_m: float) -> np.ndarray:
    """Per-component whitening ``1 / sigma`` of a residual (omega, v): metres and radians do not mix unweighted.

    >>> weights(1e-4, 2e-4)
    array([10000., 10000., 10000.,  5000.,  5000.,  5000.])
    """
    return np.r_[np.full(3, 1 / sigma_rot_rad), np.full(3, 1 / sigma_trans_m)]


# ----------------------------------------------------------------------------------------------------------------
# tracker measurements (a fixed base measured by a motion-capture system, or a head camera watching a hand)


def tracker_tool(chain: Chain, q, x_tracker, p):
    """``X^-1 g(q)``: the tool frame in the tracker's frame, ``X = e^[x_tracker]`` the tracker in the base."""
    return lie.inverse(lie.exp(x_tracker)) @ chain.fk_sym(q, p)


def point_residual(T_tracker_tool, p_meas, m_tool):
    """``p_meas - T m``: a marker point measured in the tracker's frame against the point ``m_tool`` of the tool
    frame carried by ``T_tracker_tool`` (:func:`tracker_tool`).

    >>> T = np.eye(4); T[:3, 3] = [1.0, 0.0, 0.0]
    >>> point_residual(T, np.array([1.0, 0.5, 0.0]), np.array([0.0, 0.5, 0.0]))
    array([0., 0., 0.])
    """
    return p_meas - (T_tracker_tool[0:3, 0:3] @ m_tool + T_tracker_tool[0:3, 3])


def tracked_pose_residual(chain: Chain, q, T_meas, x_tracker, y_marker, p):
    """``log((X^-1 g(q) Y)^-1 T_meas)``: a marker body's pose measured in the tracker's frame, with
    ``X = e^[x_tracker]`` (tracker in base) and ``Y = e^[y_marker]`` (marker body in tool); in the body frame,
    so that pose noise ``T e^[e]`` gives r = e."""
    predicted = tracker_tool(chain, q, x_tracker, p) @ lie.exp(y_marker)
    return lie.log(lie.inverse(predicted) @ T_meas)
