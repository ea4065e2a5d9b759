"""What the data can identify: SVD of the whitened Jacobian, rank, named null directions, base parameters.

Relative poses cannot see the first link of a chain (the sole block), nor, for every joint, rotation about and
translation along its axis (they commute with the joint's motion): 18 of the 42 parameters of one 6-joint
leg. When two legs share the camera mount, the mount trades with both hip origins (6 more). Beyond these
*structural* directions, a given walk may excite some combinations only weakly; their estimate would be
noise. poecal identifies a direction only if its predicted standard deviation is at most ``max_std``
(metre-equivalents, rotations counted at the lever ``length_m``); the others stay at nominal (or at the prior)
and are reported by name.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .. import linalg
from ..geometry.chain import is_rotation
from ..options import DEFAULT_MAX_STD, LEVER_M

__all__ = ["schur_information", "DETERMINED", "STRUCTURAL_RTOL", "parameter_scale", "Identifiability", "analyse", "pivoted_columns",
           "covariance", "classify", "determined_directions"]

#: A direction is determined by the data when its posterior std is at most this fraction of its prior std.
DETERMINED = 0.5
#: Singular values below this fraction of the largest are structural zeros.
STRUCTURAL_RTOL = 1e-9


def parameter_scale(names: Sequence[str], length_m: float = LEVER_M) -> np.ndarray:
    """Metre-equivalent size of one unit of each parameter (``length_m`` per radian, 1 per metre)."""
    return np.where(is_rotation(names), length_m, 1.0)


@dataclass(frozen=True, eq=False)
class Identifiability:
    names: tuple[str, ...]
    singular_values: np.ndarray  # of the whitened, scaled Jacobian
    structural_rank: int
    rank: int  # identified directions (std <= max_std)
    max_std: float
    basis: np.ndarray  # (P, rank) identified directions in parameter units, orthonormal in scaled units
    scale: np.ndarray  # (P,) metre-equivalent scale used
    null_directions: list = field(default_factory=list)  # named, unidentified (structural first)
    identifiable: np.ndarray = None  # (P,) bool: the parameter alone lies in the identified subspace
    base_parameters: tuple[str, ...] = ()  # a maximal identifiable subset (QR with column pivoting)

    @property
    def condition_number(self) -> float:
        s = self.singular_values
        return float(s[0] / s[self.rank - 1]) if self.rank else float("inf")


def analyse(J_whitened: np.ndarray, names: Sequence[str], max_std: float = DEFAULT_MAX_STD,
            length_m: float = LEVER_M, sigma_scale: float = 1.0, details: bool = True) -> Identifiability:
    """Identifiability of the parameters from the stacked whitened Jacobian (rows = whitened residuals), or any
    matrix with the same Gram ``J^T J`` (the square-root form of :meth:`poecal.estimation.problem.Problem.linearise`).

    ``sigma_scale`` multiplies the assumed measurement std (e.g. a reduced chi-square estimate);
    ``details=False`` skips naming the null directions and the base parameters (a solver's inner loop).

    >>> J = np.array([[1.0, 1.0, 0.0], [2.0, 2.0, 0.0], [0.0, 0.0, 1e3]])
    >>> a = analyse(J, ["a.vx", "b.vx", "c.vx"], max_std=1e-2)
    >>> a.structural_rank, a.rank, [(d["kind"], d["label"]) for d in a.null_directions]
    (2, 1, [('weak', '+1*a.vx +1*b.vx'), ('structural', '+1*a.vx -1*b.vx')])
    """
    names = tuple(names)
    scale = parameter_scale(names, length_m)
    Js = J_whitened / scale[None, :]  # columns per metre-equivalent
    P = len(names)
    # U is never needed: for tall J, the SVD of its R factor has the same singular values and V (backward
    # stable, and twice as fast); V is complete whenever there are at least P rows
    tall = Js.shape[0] > 2 * P
    _, s, Vt = linalg.svd(np.linalg.qr(Js, mode="r") if tall else Js, full_matrices=Js.shape[0] < P)
    s_full = np.zeros(P)
    s_full[: s.size] = s
    structural = int((s_full > STRUCTURAL_RTOL * s_full[0]).sum()) if s_full[0] > 0 else 0
    std = np.where(s_full > 0, sigma_scale / np.where(s_full > 0, s_full, 1.0), np.inf)
    rank = int(((std <= max_std) & (np.arange(P) < structural)).sum())
    V = Vt.T
    # parameters the data cannot see at all (zero columns up to rounding, e.g. the first link) get exactly no
    # component, not the ~1e-11 that rounding in the SVD would give them
    col = np.linalg.norm(Js, axis=0)
    V[col <= STRUCTURAL_RTOL * max(col.max(), 1e-300), :rank] = 0.0
    basis = V[:, :rank] / scale[:, None]  # parameter-unit directions
    # per-parameter identifiability: its (scaled) unit vector lies in the identified subspace
    proj = (V[:, :rank] ** 2).sum(1)
    identifiable = proj > 1 - 1e-6
    null, base = [], ()
    if details:
        null = _named_directions(V[:, rank:structural], names, scale, "weak") + \
            _named_directions(V[:, structural:], names, scale, "structural")
    if rank and details:
        base = tuple(names[i] for i in sorted(pivoted_columns(Js, rank)))
    return Identifiability(names, s_full, structural, rank, max_std, basis, scale, null, identifiable, base)


def pivoted_columns(M: np.ndarray, k: int) -> list[int]:
    """The first ``k`` columns QR with column pivoting picks (the largest remaining norm after projecting out
    the columns already picked): a maximal well-conditioned subset. Any matrix with ``M^T M`` equal to a
    Jacobian's Gram picks the same columns.

    >>> pivoted_columns(np.array([[1.0, 2.0, 0.0], [0.0, 0.0, 1.0]]), 2)
    [1, 2]
    """
    M = np.array(M, float)
    chosen: list[int] = []
    for _ in range(min(k, M.shape[1])):
        norms = (M * M).sum(0)
        norms[chosen] = -1.0
        j = int(np.argmax(norms))
        if norms[j] <= 0:
            break
        q = M[:, j] / np.sqrt(norms[j])
        M -= np.outer(q, q @ M)
        chosen.append(j)
    return chosen


def _named_directions(N: np.ndarray, names, scale, kind: str) -> list:
    """Readable basis of a subspace: each direction led by one parameter (a unit move of it) and the
    compensating moves of the others, found by elimination with complete pivoting (the largest remaining
    entry leads), so that no direction is named after a parameter it barely touches."""
    if N.shape[1] == 0:
        return []
    R, pivots = _eliminate(N.T.copy())
    out = []
    for row, piv in zip(R, pivots):
        coeffs = row / scale  # back to parameter units
        coeffs = coeffs / coeffs[piv]
        terms = {names[j]: float(c) for j, c in enumerate(coeffs) if abs(c) > 1e-6}
        top = sorted(terms.items(), key=lambda kv: (kv[0] != names[piv], -abs(kv[1])))
        label = " ".join(f"{c:+.3g}*{n}" for n, c in top[:6]) + (" ..." if len(top) > 6 else "")
        out.append({"kind": kind, "pivot": names[piv], "terms": terms, "label": label})
    return out


def _eliminate(A: np.ndarray, tol: float = 1e-9) -> tuple[np.ndarray, list[int]]:
    """Gauss-Jordan elimination with complete pivoting: rows with a 1 at their pivot and 0 at the others'."""
    A = A.astype(float)
    rows, cols = A.shape
    pivots: list[int] = []
    free = np.ones(cols, bool)
    for r in range(rows):
        sub = np.abs(A[r:, :]) * free[None, :]
        i, c = np.unravel_index(np.argmax(sub), sub.shape)
        if sub[i, c] < tol:
            break
        p = r + i
        A[[r, p]] = A[[p, r]]
        A[r] /= A[r, c]
        for k in range(rows):
            if k != r:
                A[k] -= A[k, c] * A[r]
        pivots.append(int(c))
        free[c] = False
    A[np.abs(A) < 1e-12] = 0.0
    return A[: len(pivots)], pivots


def covariance(J_whitened: np.ndarray, ident: Identifiability, sigma_scale: float = 1.0) -> np.ndarray:
    """Covariance (P, P) of the identified combinations: ``sigma^2 (J^T W J)^+`` on the identified subspace."""
    B = ident.basis  # (P, r)
    JB = J_whitened @ B
    info = JB.T @ JB
    return sigma_scale**2 * B @ np.linalg.solve(info, B.T) if ident.rank else np.zeros((len(ident.names),) * 2)


def schur_information(A: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """The square-root information of the parameters at boolean ``keep`` with the others eliminated (their Schur
    complement): ``A``'s kept columns projected off the span of the others'.

    >>> A = np.array([[1.0, 1.0], [0.0, 1.0]])
    >>> schur_information(A, np.array([True, False])).T @ schur_information(A, np.array([True, False]))
    array([[0.5]])
    """
    keep = np.asarray(keep, bool)
    Q, _ = np.linalg.qr(A[:, ~keep])
    return A[:, keep] - Q @ (Q.T @ A[:, keep])


def classify(A: np.ndarray, names: Sequence[str], prior_std: np.ndarray, noise_scale: float,
             determined: float = DETERMINED, length_m: float = LEVER_M, details: bool = True) -> Identifiability:
    """What the data decided and what the prior decided, from the square-root form ``A`` of the whitened
    Jacobian and a Gaussian prior of std ``prior_std`` (per parameter) at noise scale ``noise_scale``.

    In prior-scaled coordinates ``u = d / prior_std`` each right singular vector of ``A diag(prior_std)``
    is a direction whose posterior std is ``s / sqrt(sigma^2 + s^2)`` of its prior std. A direction is
    *determined* by the data when that ratio is at most ``determined`` (``rank`` counts them), *weak* (the
    prior holds it) when it is larger but the direction is visible, *structural* when relative poses cannot
    see it at all (``sigma`` below :data:`STRUCTURAL_RTOL` of the largest). ``singular_values`` are
    ``sigma / s``: the data's information relative to the prior's, per direction.

    >>> a = classify(np.array([[1e3, 0.0], [0.0, 1e-1]]), ["a.vx", "b.vx"], np.array([1e-2, 1e-2]), 1.0)
    >>> a.rank, a.structural_rank, [d["kind"] for d in a.null_directions]
    (1, 2, ['weak'])
    """
    names = tuple(names)
    P = len(names)
    scale = parameter_scale(names, length_m)
    tau = np.asarray(prior_std, float)
    Au = A * tau[None, :]
    _, s, Vt = linalg.svd(Au, full_matrices=Au.shape[0] < P)
    V = Vt.T
    s_full = np.zeros(P)
    s_full[: s.size] = s
    structural = int((s_full > STRUCTURAL_RTOL * s_full[0]).sum()) if s_full[0] > 0 else 0
    ratio = noise_scale / np.sqrt(s_full**2 + noise_scale**2)  # posterior std / prior std
    rank = int(((ratio <= determined) & (np.arange(P) < structural)).sum())
    W = scale[:, None] * (tau[:, None] * V)  # the directions in scaled (metre-equivalent) units

    def orth(M):
        return np.linalg.qr(M)[0] if M.shape[1] else M

    col = np.linalg.norm(A / scale[None, :], axis=0)
    invisible = col <= STRUCTURAL_RTOL * max(col.max(), 1e-300)
    Q_det = orth(W[:, :rank])
    Q_det[invisible] = 0.0
    basis = Q_det / scale[:, None]
    identifiable = (Q_det**2).sum(1) > 1 - 1e-6
    null, base = [], ()
    if details:
        null = _named_directions(orth(W[:, rank:structural]), names, scale, "weak") + \
            _named_directions(orth(W[:, structural:]), names, scale, "structural")
        if rank:
            base = tuple(names[i] for i in sorted(pivoted_columns(A / scale[None, :], rank)))
    return Identifiability(names, s_full / max(noise_scale, 1e-300), structural, rank, float("nan"), basis, scale,
                           null, identifiable, base)


def determined_directions(ident: Identifiability, params, nominal, covariance: np.ndarray,
                          prior_std: np.ndarray | None = None, actual=None, top: int = 4) -> list[dict]:
    """The combinations of parameters the data determine, best determined first: the principal axes of the
    posterior covariance inside the determined subspace, each a unit vector in metre-equivalent units with
    its estimate, std, prior std (when there is a prior) and true value (when known), all metre-equivalent,
    and a label of its ``top`` largest terms."""
    B = ident.basis * ident.scale[:, None]  # orthonormal in scaled units
    if B.shape[1] == 0:
        return []
    sc = ident.scale
    C = covariance * sc[:, None] * sc[None, :]
    w, U = np.linalg.eigh(B.T @ C @ B)
    D = B @ U  # principal axes, unit in scaled units, in order of increasing posterior variance
    dev = (np.asarray(params) - nominal) * sc
    true = None if actual is None else (np.asarray(actual) - nominal) * sc
    out = []
    for k in range(D.shape[1]):
        v = D[:, k] * (1.0 if D[np.argmax(np.abs(D[:, k])), k] > 0 else -1.0)  # the largest term positive
        order = np.argsort(-np.abs(v))[:top]
        label = " ".join(f"{v[i]:+.2f}*{ident.names[i]}" for i in order if abs(v[i]) > 0.05)
        if np.sum(np.abs(v) > 0.05) > top:
            label += " ..."
        d = {"direction": k, "label": label, "lead": ident.names[order[0]],
             "estimate_mm": float(v @ dev) * 1e3, "std_mm": float(np.sqrt(max(w[k], 0.0))) * 1e3,
             "prior_std_mm": float(np.sqrt(v**2 @ (np.asarray(prior_std) * sc) ** 2)) * 1e3
             if prior_std is not None else float("nan"),
             "actual_mm": float(v @ true) * 1e3 if true is not None else float("nan"),
             "terms": {ident.names[i]: float(v[i]) for i in np.flatnonzero(np.abs(v) > 1e-3)}}
        out.append(d)
    return out
