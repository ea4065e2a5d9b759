"""SO(3) and SE(3) as CasADi SX expressions.

Conventions (the paper's): a twist is ``xi = (omega, v)``, rotation first; ``hat(xi)`` is the 4x4 matrix
``[[hat3(omega), v], [0, 0]]``; ``exp`` maps se(3) to SE(3); metres and radians.

Every operation is written once, symbolically. Called with CasADi ``SX``/``MX`` it returns an expression;
called with numbers (lists, numpy arrays, ``DM``) it evaluates the same expression through a cached
``casadi.Function`` and returns numpy. A leading batch axis (``(N, 6)`` twists, ``(N, 4, 4)`` poses) is
evaluated with ``Function.map`` in one call.

Singularities are handled branch-free in the style of jaxlie: every formula that divides by ``theta`` is
split at ``theta**2 < SMALL`` into its Taylor series and its exact form, and the exact form is fed a *safe
argument* (``theta = sqrt(if_else(small, 1, theta2))``). CasADi computes both branches of ``if_else``; the
safe argument keeps the untaken branch finite so that no ``0 * inf`` reaches a reverse-mode derivative.

>>> import numpy as np
>>> T = exp([0, 0, np.pi / 2, 1.0, 0, 0])
>>> np.round(T, 6)
array([[ 0.     , -1.     ,  0.     ,  0.63662],
       [ 1.     ,  0.     ,  0.     ,  0.63662],
       [ 0.     ,  0.     ,  1.     ,  0.     ],
       [ 0.     ,  0.     ,  0.     ,  1.     ]])
>>> np.round(log(T), 6)
array([0.      , 0.      , 1.570796, 1.      , 0.      , 0.      ])
"""

from __future__ import annotations

import functools
from typing import Callable, Sequence

import casadi as cs
import numpy as np

from . import batch

__all__ = [
    "hat3",
    "vee3",
    "hat",
    "vee",
    "exp_so3",
    "log_so3",
    "exp",
    "log",
    "inverse",
    "adjoint",
    "ad",
    "jac_left_so3",
    "jac_left_so3_inv",
    "jac_left",
    "jac_left_inv",
    "jac_right",
    "jac_right_inv",
    "quat_from_matrix",
    "matrix_from_quat",
    "coefficient",
]

#: theta**2 below which the Taylor series is used. With five series terms the truncation error at the
#: switch is < 1e-16 and the worst cancellation of the exact forms (``(2 t - 3 sin t + t cos t) / t^5``)
#: is ~ eps / theta**4 = 4e-14; both sides of the switch agree to ~1e-13.
SMALL = 0.05

#: Quaternion vector norm squared below which ``atan2(n, w) / n`` uses its series (u = n^2 / w^2).
_SMALL_QUAT = 1e-3


# --------------------------------------------------------------------------------------------------------------
# numeric dispatch


def _is_symbolic(x) -> bool:
    return isinstance(x, (cs.SX, cs.MX))


@functools.lru_cache(maxsize=None)
def _function(name: str, fn: Callable, shapes: tuple) -> cs.Function:
    args = [cs.SX.sym(f"x{i}", *s) for i, s in enumerate(shapes)]
    return cs.Function(name, args, [cs.densify(fn(*args))])  # dense: numpy memory holds every entry


def _column_major(x: np.ndarray, shape: tuple) -> tuple[np.ndarray, int | None]:
    """(memory, N) of one input: its values in the column-major layout a mapped function reads (per item for a
    batch of N), N None for an unbatched input."""
    rows, cols = shape
    if cols == 1:
        if x.shape == (rows,) or x.shape == (rows, 1):
            return np.ascontiguousarray(x.reshape(rows)), None
        if x.ndim == 2 and x.shape[1] == rows:
            return np.ascontiguousarray(x), x.shape[0]
    else:
        if x.shape == (rows, cols):
            return np.ascontiguousarray(x.T), None
        if x.ndim == 3 and x.shape[1:] == (rows, cols):
            return np.ascontiguousarray(x.transpose(0, 2, 1)), x.shape[0]
    raise ValueError(f"expected shape {(rows,) if cols == 1 else (rows, cols)} or a batch of them, got {x.shape}")


def _evaluate(f: cs.Function, args) -> np.ndarray:
    """``f`` (one output) at numpy ``args`` in its input shapes or batches of them, evaluated straight from and
    into numpy memory (:func:`poecal.geometry.batch.run_mapped`: a DM -> numpy conversion cost more than the
    operation)."""
    mems, ns = zip(*[_column_major(np.asarray(a, float), f.size_in(i)) for i, a in enumerate(args)])
    sizes = {n for n in ns if n is not None}
    if len(sizes) > 1:
        raise ValueError(f"{f.name()}: inconsistent batch sizes {sorted(sizes)}")
    n = sizes.pop() if sizes else None
    rows, cols = f.size_out(0)
    if n == 0:
        return np.zeros((0, rows) if cols == 1 else (0, rows, cols))
    out = np.empty((n or 1, cols, rows))
    batch.run_mapped(f, n or 1, list(mems), [out], shared=tuple(i for i, k in enumerate(ns) if k is None and n))
    y = out.transpose(0, 2, 1)  # (N, rows, cols)
    if n is None:
        return y[0, :, 0].copy() if cols == 1 else y[0].copy()
    return out[:, 0, :] if cols == 1 else y.copy()


def _op(*shapes: tuple) -> Callable:
    """Make a symbolic operation also accept numbers, evaluated via one cached ``casadi.Function``."""

    def decorate(fn: Callable) -> Callable:
        @functools.wraps(fn)
        def wrapper(*args):
            if any(_is_symbolic(a) for a in args):
                return fn(*[a if _is_symbolic(a) else cs.DM(np.asarray(a, float)) for a in args])
            return _evaluate(_function(fn.__name__, fn, shapes), args)

        wrapper.symbolic = fn
        return wrapper

    return decorate


# --------------------------------------------------------------------------------------------------------------
# series-or-exact scalar coefficients of theta


def _series(theta2, coeffs: Sequence[float]):
    """sum_k coeffs[k] * theta2**k by Horner's rule."""
    acc = coeffs[-1]
    for c in reversed(coeffs[:-1]):
        acc = c + theta2 * acc
    return acc


def _safe_theta(theta2, small: float = SMALL):
    """(is_small, theta) with theta evaluated at a safe argument where the series is used."""
    is_small = theta2 < small
    return is_small, cs.sqrt(cs.if_else(is_small, 1.0, theta2))


def coefficient(theta2, exact: Callable, coeffs: Sequence[float]):
    """A scalar function of ``theta`` that is 0/0 at zero, branch-free: its Taylor series in ``theta**2``
    (``coeffs``) below :data:`SMALL`, ``exact(theta)`` at a safe argument above."""
    is_small, theta = _safe_theta(theta2)
    return cs.if_else(is_small, _series(theta2, coeffs), exact(theta))


# Taylor coefficients in theta**2 (derived symbolically; see tests/test_lie.py for the cross-check).
_SINC = (1.0, -1 / 6, 1 / 120, -1 / 5040, 1 / 362880)  # sin t / t
_COSC = (1 / 2, -1 / 24, 1 / 720, -1 / 40320, 1 / 3628800)  # (1 - cos t) / t^2
_SINC3 = (1 / 6, -1 / 120, 1 / 5040, -1 / 362880, 1 / 39916800)  # (t - sin t) / t^3
_JINV = (1 / 12, 1 / 720, 1 / 30240, 1 / 1209600, 1 / 47900160)  # 1/t^2 - sin t / (2 t (1 - cos t))
_Q2 = (1 / 24, -1 / 720, 1 / 40320, -1 / 3628800, 1 / 479001600)  # (t^2 + 2 cos t - 2) / (2 t^4)
_Q3 = (1 / 120, -1 / 2520, 1 / 120960, -1 / 9979200, 1 / 1245404160)  # (2t - 3 sin t + t cos t) / (2 t^5)


def sinc(theta2):
    return coefficient(theta2, lambda t: cs.sin(t) / t, _SINC)


def cosc(theta2):
    return coefficient(theta2, lambda t: (1 - cs.cos(t)) / t**2, _COSC)


def sinc3(theta2):
    return coefficient(theta2, lambda t: (t - cs.sin(t)) / t**3, _SINC3)


def jinv_coefficient(theta2):
    # 1/t^2 - (1 + cos t) / (2 t sin t), written with sin t / (1 - cos t) so that theta = pi is finite.
    return coefficient(theta2, lambda t: 1 / t**2 - cs.sin(t) / (2 * t * (1 - cs.cos(t))), _JINV)


def q2_coefficient(theta2):
    return coefficient(theta2, lambda t: (t**2 + 2 * cs.cos(t) - 2) / (2 * t**4), _Q2)


def q3_coefficient(theta2):
    return coefficient(theta2, lambda t: (2 * t - 3 * cs.sin(t) + t * cs.cos(t)) / (2 * t**5), _Q3)


# --------------------------------------------------------------------------------------------------------------
# hat / vee


@_op((3, 1))
def hat3(omega):
    """so(3) hat: the skew matrix with ``hat3(a) @ b == cross(a, b)`` (paper eq. 7).

    >>> hat3([1, 2, 3])
    array([[ 0., -3.,  2.],
           [ 3.,  0., -1.],
           [-2.,  1.,  0.]])
    """
    w0, w1, w2 = omega[0], omega[1], omega[2]
    z = cs.SX(0) if isinstance(omega, cs.SX) else 0 * w0
    return cs.vertcat(
        cs.horzcat(z, -w2, w1),
        cs.horzcat(w2, z, -w0),
        cs.horzcat(-w1, w0, z),
    )


@_op((3, 3))
def vee3(W):
    """Inverse of :func:`hat3` (reads the skew part only).

    >>> vee3(hat3([1, 2, 3]))
    array([1., 2., 3.])
    """
    return cs.vertcat(W[2, 1] - W[1, 2], W[0, 2] - W[2, 0], W[1, 0] - W[0, 1]) / 2


@_op((6, 1))
def hat(xi):
    """se(3) hat of a twist ``(omega, v)`` (paper eq. 6).

    >>> hat([0, 0, 1, 4, 5, 6]) + 0.0  # (+ 0.0 folds -0.0 for printing)
    array([[ 0., -1.,  0.,  4.],
           [ 1.,  0.,  0.,  5.],
           [ 0.,  0.,  0.,  6.],
           [ 0.,  0.,  0.,  0.]])
    """
    return cs.vertcat(cs.horzcat(hat3.symbolic(xi[0:3]), xi[3:6]), cs.DM.zeros(1, 4))


@_op((4, 4))
def vee(X):
    """Inverse of :func:`hat`.

    >>> vee(hat([1, 2, 3, 4, 5, 6]))
    array([1., 2., 3., 4., 5., 6.])
    """
    return cs.vertcat(vee3.symbolic(X[0:3, 0:3]), X[0:3, 3])


# --------------------------------------------------------------------------------------------------------------
# exponential and logarithm


@_op((3, 1))
def exp_so3(omega):
    """Rodrigues' formula ``R = I + sinc [w] + cosc [w]^2``.

    >>> np.round(exp_so3([0, 0, np.pi / 2]), 12)
    array([[ 0., -1.,  0.],
           [ 1.,  0.,  0.],
           [ 0.,  0.,  1.]])
    """
    theta2 = cs.dot(omega, omega)
    W = hat3.symbolic(omega)
    return _eye(omega, 3) + sinc(theta2) * W + cosc(theta2) * (W @ W)


def _left_jacobian_so3_sym(omega):
    theta2 = cs.dot(omega, omega)
    W = hat3.symbolic(omega)
    return _eye(omega, 3) + cosc(theta2) * W + sinc3(theta2) * (W @ W)


def _eye(like, n):
    return cs.MX.eye(n) if isinstance(like, cs.MX) else cs.SX.eye(n)


@_op((6, 1))
def exp(xi):
    """SE(3) exponential of a twist ``(omega, v)``: ``[[exp_so3(w), J_l(w) v], [0, 1]]``.

    >>> exp([0, 0, 0, 1, 2, 3])
    array([[1., 0., 0., 1.],
           [0., 1., 0., 2.],
           [0., 0., 1., 3.],
           [0., 0., 0., 1.]])
    """
    omega, v = xi[0:3], xi[3:6]
    R = exp_so3.symbolic(omega)
    p = _left_jacobian_so3_sym(omega) @ v
    return cs.vertcat(cs.horzcat(R, p), cs.horzcat(0, 0, 0, 1))


@_op((3, 3))
def quat_from_matrix(R):
    """Unit quaternion ``(w, x, y, z)`` with ``w >= 0`` of a rotation matrix, by Shepperd's method.

    Shepperd picks the largest of ``w, |x|, |y|, |z|`` (at least 1/2) to divide by, so the result stays at
    machine precision everywhere, including rotations by pi. The sign is then chosen so that ``w >= 0``
    (``w = 0`` exactly, a half turn: the component Shepperd solved for is positive).

    >>> np.round(quat_from_matrix(np.diag([1.0, -1.0, -1.0])), 12)
    array([0., 1., 0., 0.])
    """
    t = R[0, 0] + R[1, 1] + R[2, 2]
    r00, r11, r22 = R[0, 0], R[1, 1], R[2, 2]
    use_w = cs.logic_and(t >= r00, cs.logic_and(t >= r11, t >= r22))
    use_x = cs.logic_and(cs.logic_not(use_w), cs.logic_and(r00 >= r11, r00 >= r22))
    use_y = cs.logic_and(cs.logic_not(cs.logic_or(use_w, use_x)), r11 >= r22)
    use_z = cs.logic_not(cs.logic_or(use_w, cs.logic_or(use_x, use_y)))

    # Each candidate's square root sees 1 unless it is the chosen one (safe argument: never sqrt(<=0)).
    def s_of(cond, arg):
        return 2 * cs.sqrt(cs.if_else(cond, arg, 1.0))

    sw = s_of(use_w, 1 + t)
    sx = s_of(use_x, 1 + r00 - r11 - r22)
    sy = s_of(use_y, 1 - r00 + r11 - r22)
    sz = s_of(use_z, 1 - r00 - r11 + r22)
    qw = cs.vertcat(sw / 4, (R[2, 1] - R[1, 2]) / sw, (R[0, 2] - R[2, 0]) / sw, (R[1, 0] - R[0, 1]) / sw)
    qx = cs.vertcat((R[2, 1] - R[1, 2]) / sx, sx / 4, (R[0, 1] + R[1, 0]) / sx, (R[0, 2] + R[2, 0]) / sx)
    qy = cs.vertcat((R[0, 2] - R[2, 0]) / sy, (R[0, 1] + R[1, 0]) / sy, sy / 4, (R[1, 2] + R[2, 1]) / sy)
    qz = cs.vertcat((R[1, 0] - R[0, 1]) / sz, (R[0, 2] + R[2, 0]) / sz, (R[1, 2] + R[2, 1]) / sz, sz / 4)
    q = cs.if_else(use_w, qw, cs.if_else(use_x, qx, cs.if_else(use_y, qy, qz)))
    # Hemisphere w >= 0. Not ca.sign: sign(0) = 0 would zero the quaternion at w = 0.
    return cs.if_else(q[0] < 0, -1.0, 1.0) * q


@_op((4, 1))
def matrix_from_quat(q):
    """Rotation matrix of a quaternion ``(w, x, y, z)``, normalised first (any non-zero scale).

    >>> np.round(matrix_from_quat([np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)]), 12) + 0.0
    array([[ 0., -1.,  0.],
           [ 1.,  0.,  0.],
           [ 0.,  0.,  1.]])
    """
    q = q / cs.sqrt(cs.dot(q, q))
    w, x, y, z = q[0], q[1], q[2], q[3]
    return cs.vertcat(
        cs.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        cs.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        cs.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


@_op((3, 3))
def log_so3(R):
    """Rotation vector of a rotation matrix, angle in [0, pi], via the Shepperd quaternion.

    ``omega = 2 atan2(|u|, w) u / |u|`` for the quaternion ``(w, u)``; exact and smooth near the identity
    (series of ``atan(x)/x``) and at machine precision up to and including pi. At exactly pi the axis sign
    is the one of :func:`quat_from_matrix` (its largest component positive).

    >>> np.round(log_so3(exp_so3([0.3, -0.2, 1.1])), 12)
    array([ 0.3, -0.2,  1.1])
    >>> np.round(log_so3(np.diag([-1.0, 1.0, -1.0])), 6)
    array([0.      , 3.141593, 0.      ])
    """
    q = quat_from_matrix.symbolic(R)
    w, u = q[0], q[1:4]
    n2 = cs.dot(u, u)
    is_small = n2 < _SMALL_QUAT
    n = cs.sqrt(cs.if_else(is_small, 1.0, n2))
    w_safe = cs.if_else(is_small, w, 1.0)  # w > 0.99 on the series branch
    x2 = n2 / (w_safe * w_safe)
    series = _series(x2, (1.0, -1 / 3, 1 / 5, -1 / 7, 1 / 9, -1 / 11)) / w_safe
    return 2 * cs.if_else(is_small, series, cs.atan2(n, w) / n) * u


@_op((4, 4))
def log(T):
    """SE(3) logarithm: the twist ``(omega, v)`` with ``exp(log(T)) == T``, rotation angle in [0, pi].

    >>> xi = np.array([0.1, -0.4, 0.7, 0.2, 0.5, -1.0])
    >>> bool(np.allclose(log(exp(xi)), xi, atol=1e-14))
    True
    """
    omega = log_so3.symbolic(T[0:3, 0:3])
    return cs.vertcat(omega, _left_jacobian_so3_inv_sym(omega) @ T[0:3, 3])


@_op((4, 4))
def inverse(T):
    """Inverse of a rigid transform, ``[[R^T, -R^T p], [0, 1]]``.

    >>> inverse(exp([0, 0, 0, 1, 2, 3]))[:3, 3]
    array([-1., -2., -3.])
    """
    Rt = T[0:3, 0:3].T
    return cs.vertcat(cs.horzcat(Rt, -Rt @ T[0:3, 3]), cs.horzcat(0, 0, 0, 1))


# --------------------------------------------------------------------------------------------------------------
# adjoints


@_op((4, 4))
def adjoint(T):
    """Adjoint ``Ad_T`` (6x6) with ``T exp(xi) T^-1 == exp(Ad_T xi)``: ``[[R, 0], [[p] R, R]]``.

    >>> adjoint(exp([0, 0, 0, 1, 0, 0]))[3:, :3]
    array([[ 0.,  0.,  0.],
           [ 0.,  0., -1.],
           [ 0.,  1.,  0.]])
    """
    R, p = T[0:3, 0:3], T[0:3, 3]
    Z = cs.DM.zeros(3, 3)
    return cs.vertcat(cs.horzcat(R, Z), cs.horzcat(hat3.symbolic(p) @ R, R))


@_op((6, 1))
def ad(xi):
    """Small adjoint ``ad_xi`` (the paper's Omega, eq. 21): ``[[[w], 0], [[v], [w]]]``; ``ad_a b`` is the Lie
    bracket of twists.

    >>> ad([0, 0, 1, 0, 0, 0]) @ np.array([1, 0, 0, 0, 0, 0])
    array([0., 1., 0., 0., 0., 0.])
    """
    W, V = hat3.symbolic(xi[0:3]), hat3.symbolic(xi[3:6])
    return cs.vertcat(cs.horzcat(W, cs.DM.zeros(3, 3)), cs.horzcat(V, W))


# --------------------------------------------------------------------------------------------------------------
# Jacobians of exp


@_op((3, 1))
def jac_left_so3(omega):
    """Left Jacobian of SO(3): ``d(exp(w)) exp(w)^-1 = [J_l(w) dw]``; also the ``V`` of ``exp``.

    >>> jac_left_so3([0, 0, 0])
    array([[1., 0., 0.],
           [0., 1., 0.],
           [0., 0., 1.]])
    """
    return _left_jacobian_so3_sym(omega)


def _left_jacobian_so3_inv_sym(omega):
    theta2 = cs.dot(omega, omega)
    W = hat3.symbolic(omega)
    return _eye(omega, 3) - 0.5 * W + jinv_coefficient(theta2) * (W @ W)


@_op((3, 1))
def jac_left_so3_inv(omega):
    """Inverse of :func:`jac_left_so3`, ``I - [w]/2 + (1/t^2 - sin t / (2 t (1 - cos t))) [w]^2``.

    >>> w = np.array([0.4, 0.1, -0.9])
    >>> bool(np.allclose(jac_left_so3_inv(w) @ jac_left_so3(w), np.eye(3), atol=1e-14))
    True
    """
    return _left_jacobian_so3_inv_sym(omega)


def _q_matrix(xi):
    """Barfoot's Q(xi) for (omega, v) order: the lower-left block of the SE(3) left Jacobian."""
    omega, v = xi[0:3], xi[3:6]
    theta2 = cs.dot(omega, omega)
    W, V = hat3.symbolic(omega), hat3.symbolic(v)
    WV, VW, WVW = W @ V, V @ W, W @ V @ W
    return (
        0.5 * V
        + sinc3(theta2) * (WV + VW + WVW)
        + q2_coefficient(theta2) * (W @ WV + VW @ W - 3 * WVW)
        + q3_coefficient(theta2) * (WVW @ W + W @ WVW)
    )


@_op((6, 1))
def jac_left(xi):
    """SE(3) left Jacobian: ``[d(exp(xi)) exp(xi)^-1]^v = J_l(xi) dxi`` (the paper's A_i, eq. 17).

    Block form ``[[J, 0], [Q, J]]`` with ``J = jac_left_so3(omega)`` and Barfoot's ``Q``.

    >>> np.round(jac_left([0, 0, 0, 1, 0, 0])[3:, :3], 12)
    array([[ 0. ,  0. ,  0. ],
           [ 0. ,  0. , -0.5],
           [ 0. ,  0.5,  0. ]])
    """
    J = _left_jacobian_so3_sym(xi[0:3])
    return cs.vertcat(cs.horzcat(J, cs.DM.zeros(3, 3)), cs.horzcat(_q_matrix(xi), J))


@_op((6, 1))
def jac_left_inv(xi):
    """Inverse of :func:`jac_left`: ``[[J^-1, 0], [-J^-1 Q J^-1, J^-1]]``.

    >>> xi = np.array([0.3, 0.2, -0.1, 0.5, -0.4, 0.2])
    >>> bool(np.allclose(jac_left_inv(xi) @ jac_left(xi), np.eye(6), atol=1e-14))
    True
    """
    Ji = _left_jacobian_so3_inv_sym(xi[0:3])
    return cs.vertcat(cs.horzcat(Ji, cs.DM.zeros(3, 3)), cs.horzcat(-Ji @ _q_matrix(xi) @ Ji, Ji))


@_op((6, 1))
def jac_right(xi):
    """SE(3) right Jacobian ``[exp(xi)^-1 d(exp(xi))]^v = J_r(xi) dxi = J_l(-xi) dxi``.

    >>> xi = np.array([0.3, 0.2, -0.1, 0.5, -0.4, 0.2])
    >>> bool(np.allclose(adjoint(exp(xi)) @ jac_right(xi), jac_left(xi), atol=1e-14))
    True
    """
    return jac_left.symbolic(-xi)


@_op((6, 1))
def jac_right_inv(xi):
    """Inverse of :func:`jac_right`, ``J_l^-1(-xi)``.

    >>> xi = np.array([0.3, 0.2, -0.1, 0.5, -0.4, 0.2])
    >>> bool(np.allclose(jac_right_inv(xi) @ jac_right(xi), np.eye(6), atol=1e-14))
    True
    """
    return jac_left_inv.symbolic(-xi)
