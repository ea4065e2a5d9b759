"""Hand-eye calibration in closed form: the fixed transform ``X`` between two frames on one rigid body from
their relative motions, ``B_i X = X A_i`` (Park & Martin 1994 for the rotation, linear least squares for the
translation).

In poecal, ``B_i`` is the camera link's motion predicted by the kinematic chain and ``A_i`` the odometry's
measured motion of its own frame; ``X = T_link_odometry`` is where the odometry's frame sits on the camera
link. A rotation of ``B`` has the axis of ``A``'s turned by ``X``'s rotation (``log R_B = R_X log R_A``), so the
rotation is the orthogonal Procrustes fit of one set of rotation vectors onto the other (any angle, 180 degrees
included); the translation then follows from ``(R_B - I) t_X = R_X t_A - t_B``, which only motions that turn
about several axes determine.

>>> import numpy as np
>>> from poecal.geometry import lie
>>> X = np.asarray(lie.exp([0.0, 0.0, np.pi / 2, 0.1, -0.2, 0.05]))   # 90 degrees about z, 0.23 m away
>>> B = np.stack([np.asarray(lie.exp(xi)) for xi in np.random.default_rng(0).normal(0, 0.2, (20, 6))])
>>> A = np.linalg.inv(X) @ B @ X
>>> fit = solve(A, B)
>>> bool(np.allclose(fit.T_b_a, X, atol=1e-9)), fit.rank
(True, 3)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import lie

__all__ = ["procrustes_rotation", "nearest_identity_about", "translation_equations", "turn_from_translations",
           "HandEye", "solve"]


def procrustes_rotation(alpha: np.ndarray, beta: np.ndarray) -> np.ndarray:
    """The rotation ``R`` minimising ``sum |beta_i - R alpha_i|^2`` over (N, 3) vectors (Kabsch): from the SVD
    of ``sum alpha_i beta_i^T``, the reflection excluded by the sign of the last singular direction.

    >>> procrustes_rotation(np.eye(3), np.array([[0., 1, 0], [-1, 0, 0], [0, 0, 1]])).round(12) + 0.0
    array([[ 0., -1.,  0.],
           [ 1.,  0.,  0.],
           [ 0.,  0.,  1.]])
    """
    U, _, Vt = np.linalg.svd(np.asarray(alpha, float).T @ np.asarray(beta, float))
    d = np.sign(np.linalg.det(Vt.T @ U.T)) or 1.0
    return Vt.T @ np.diag([1.0, 1.0, d]) @ U.T


def nearest_identity_about(R: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Of the rotations ``R_u(phi) R`` (``R`` turned about the unit axis ``u``), the one nearest the identity
    (largest trace): ``phi = atan2(tr([u]x R), -tr([u]x^2 R))``. The motions of a walk that turns about one
    axis only determine a hand-eye rotation up to such a turn; this picks the URDF's frame about it.

    >>> u = np.array([0.0, 0.0, 1.0])
    >>> R = np.asarray(lie.exp_so3([0.0, 0.0, 2.5]))
    >>> bool(np.allclose(nearest_identity_about(R, u), np.eye(3)))
    True
    """
    u = np.asarray(u, float)
    K = np.asarray(lie.hat3(u))
    phi = np.arctan2(float(np.trace(K @ R)), -float(np.trace(K @ K @ R)))
    return np.asarray(lie.exp_so3(u * phi)).reshape(3, 3) @ R


def translation_equations(R: np.ndarray, A: np.ndarray, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(M, y)`` of ``M t = y``, stacked ``(R_B - I) t = R t_A - t_B`` (the translation of ``B X = X A`` for a
    rotation ``R`` of ``X``)."""
    return (B[:, :3, :3] - np.eye(3)).reshape(-1, 3), (A[:, :3, 3] @ R.T - B[:, :3, 3]).reshape(-1)


def turn_from_translations(R: np.ndarray, u: np.ndarray, A: np.ndarray, B: np.ndarray, steps: int = 720
                           ) -> tuple[np.ndarray, float]:
    """``(R_u(phi) R, var(phi))``: the turn about ``u`` that the rotations leave open, chosen by the translation
    equations' least-squares residual (a scan over the whole circle, refined by a parabola; the variance from the
    residual's curvature). A walk that yaws only still moves the camera: its translations fix the yaw."""
    u = np.asarray(u, float)

    def turned(phi):
        return np.asarray(lie.exp_so3(u * phi)).reshape(3, 3) @ R

    M, _ = translation_equations(R, A, B)
    Q, _ = np.linalg.qr(M)  # residual of the best t: y minus its projection on M's columns
    # Rodrigues: R_u(phi) = I + sin(phi) K + (1 - cos(phi)) K^2, so the equations' right side is affine in
    # (1, sin, 1 - cos) and the residual's square a quadratic form in them: every angle of the scan at once
    K = np.array([[0.0, -u[2], u[1]], [u[2], 0.0, -u[0]], [-u[1], u[0], 0.0]])
    t_A = A[:, :3, 3]
    Y = np.stack([translation_equations(R, A, B)[1], (t_A @ (K @ R).T).reshape(-1),
                  (t_A @ (K @ K @ R).T).reshape(-1)])
    P = Y - (Y @ Q) @ Q.T
    G = P @ P.T

    def cost(phi):
        phi = np.asarray(phi, float)
        v = np.stack([np.ones_like(phi), np.sin(phi), 1.0 - np.cos(phi)])
        return np.einsum("i...,ij,j...->...", v, G, v)

    grid = np.linspace(-np.pi, np.pi, steps, endpoint=False)
    c = cost(grid)
    k = int(np.argmin(c))
    h = grid[1] - grid[0]
    c0, cm, cp = c[k], c[k - 1], c[(k + 1) % steps]
    curv = (cp - 2 * c0 + cm) / h ** 2
    phi = grid[k] + (0.5 * h * (cm - cp) / (cp - 2 * c0 + cm) if cp - 2 * c0 + cm > 0 else 0.0)
    c_min = float(cost(phi))
    st2 = c_min / max(M.shape[0] - 4, 1)
    var = 2 * st2 / curv if curv > 0 else np.inf
    return turned(phi), float(var)


@dataclass(frozen=True)
class HandEye:
    """The fitted transform and how well the motions determine it."""

    T_b_a: np.ndarray  # (4, 4) X: frame a (the odometry's) in frame b (the camera link)
    rot_std_rad: np.ndarray  # (3,) std of the rotation about the axes of frame b (inf: not determined)
    trans_std_m: np.ndarray  # (3,) std of the translation along the singular directions below (inf: not determined)
    trans_directions: np.ndarray  # (3, 3) rows: the translation's directions, best determined first
    rank: int  # rotation axes the motions determine (3 needs turns about two axes that are not parallel)
    rot_rms_rad: float  # per-component residual of the rotation vectors after the fit
    trans_rms_m: float  # per-component residual of the translation equations after the fit

    @property
    def angle_rad(self) -> float:
        return float(np.linalg.norm(np.asarray(lie.log_so3(self.T_b_a[:3, :3])).reshape(3)))


def solve(A: np.ndarray, B: np.ndarray, max_rot_std_rad: float = 0.02, max_trans_std_m: float = 0.005) -> HandEye:
    """``X`` with ``B_i X = X A_i`` for (N, 4, 4) motions ``A`` (of frame a, measured) and ``B`` (of frame b,
    predicted: the information is judged from them).

    The rotation is :func:`procrustes_rotation` of the motions' rotation vectors (weighted by their size, as a
    least-squares fit of them is). Its information is that of ``B``'s rotation vectors ``beta``
    (``sum |beta|^2 I - beta beta^T``): about an axis the motions do not turn across (std above
    ``max_rot_std_rad`` from the residual scatter) the turn is the one the translations fit best
    (:func:`turn_from_translations`) if they determine it, else the one nearest the identity
    (:func:`nearest_identity_about`); about two or three such axes the rotation is the identity. The translation is the
    least-squares solution along the directions whose std stays below ``max_trans_std_m`` and zero along the
    others (the motions say nothing there: frame a's origin is taken at frame b's).
    """
    A, B = np.asarray(A, float), np.asarray(B, float)
    alpha = np.asarray(lie.log_so3(A[:, :3, :3])).reshape(-1, 3)
    beta = np.asarray(lie.log_so3(B[:, :3, :3])).reshape(-1, 3)
    R = procrustes_rotation(alpha, beta)
    dof = max(3 * len(beta) - 3, 1)
    # beta_i = exp(d) R alpha_i ~ R alpha_i - [beta_i]x d: information sum (|beta|^2 I - beta beta^T) / s^2
    w, V = np.linalg.eigh((beta ** 2).sum() * np.eye(3) - beta.T @ beta)
    s2 = float(((beta - alpha @ R.T) ** 2).sum()) / dof
    # no turn at all across a direction (below 1 urad over all motions) determines nothing there, noise or not
    var = np.where(w > 1e-12, s2 / np.maximum(w, 1e-300), np.inf)
    free = var > max_rot_std_rad ** 2
    if free.sum() >= 2:  # no turn, or turns about one axis too small to see: the URDF's frame
        R = np.eye(3)
    elif free.sum() == 1:  # turns about one axis: the translations may fix the turn about it, else the URDF's
        R = nearest_identity_about(R, V[:, 0])
        turned, phi_var = turn_from_translations(R, V[:, 0], A, B)
        if phi_var <= max_rot_std_rad ** 2:
            R, free[0], w[0] = turned, False, s2 / phi_var
    r = beta - alpha @ R.T
    s2 = float((r ** 2).sum()) / dof
    var = np.where(free, 0.0, s2 / np.maximum(w, 1e-300))
    # about an axis of frame b with a share of an undetermined direction: not determined
    rot_std = np.where((V[:, free] ** 2).sum(axis=1) > 1e-2, np.inf, np.sqrt(V ** 2 @ var))
    M, y = translation_equations(R, A, B)
    U, S, Vt = np.linalg.svd(M, full_matrices=False)
    coef = U.T @ y
    res = y - M @ (Vt.T @ (coef / np.maximum(S, 1e-300)))
    st2 = float(res @ res) / max(y.size - 3, 1)
    trans_std = np.sqrt(st2) / np.maximum(S, 1e-300)
    keep = trans_std <= max_trans_std_m
    t = Vt.T @ np.where(keep, coef / np.maximum(S, 1e-300), 0.0)
    res = y - M @ t
    X = np.eye(4)
    X[:3, :3], X[:3, 3] = R, t
    return HandEye(X, rot_std, np.where(keep, trans_std, np.inf), Vt, int(3 - free.sum()),
                   float(np.sqrt((r ** 2).mean())), float(np.sqrt(res @ res / res.size)))
