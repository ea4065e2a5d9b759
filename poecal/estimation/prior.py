"""A Gaussian prior on the joint-origin deviations whose scale the data chooses: type-II maximum likelihood.

The deviations ``d = p - nominal`` get a prior ``N(0, S)``, ``S = diag(tau_g^2)`` with one std per group of
parameters (translations and rotations by default; optionally per joint), and the whitened residuals carry
noise ``N(0, s^2)`` with ``s`` a factor on the stated noise. Around a parameter vector the residuals are
linear in ``d``, ``y = J d + e``; the marginal likelihood (evidence) of the data under the prior,

    log p(y | tau, s) = -1/2 [ n log(2 pi s^2) + log det(I + S J^T J / s^2) + (|y|^2 - y^T J M^-1 J^T y) / s^2 ],
    M = J^T J + s^2 S^-1,

is maximised over ``tau`` and ``s`` by MacKay's fixed point (``tau_g^2 = |m_g|^2 / gamma_g``,
``s^2 = |y - J m|^2 / (n - gamma)``, with ``m`` the posterior mean and ``gamma_g`` the number of the group's
parameters the data determine), computed on the square-root form of the problem through one SVD per
iteration, exact at any noise level (a noise-free walk included). The posterior mean is the MAP estimate
that Gauss-Newton then reaches on the nonlinear problem, and the posterior covariance
``(J^T J / s^2 + S^-1)^-1`` gives every parameter and every prediction an honest std, the prior's own in
the directions the data cannot see.

Why the evidence and not leave-phases-out cross-validation (``python studies/prior_choice.py``: DYROS-JET,
15 s circle, paper noise, random +-5 mm / +-10 mrad deformations, 3 seeds, 5 folds of whole support phases over
six fixed scales): the held-out error of the evidence's choice is 1.01-1.09x the best scale of the sweep
(chosen with the truth), cross-validation's 1.06-1.34x (it picked 1 mm once, where the best was 3 mm);
the evidence needs one fit (0.05 s) where cross-validation needed 36 (1.7 s), uses every phase for the
estimate, and gives the noise scale in the same step. ``studies/estimator.toml`` compares it with fixed scales
and truncation on three robots.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .. import linalg
from ..geometry.chain import is_rotation
from ..options import LEVER_M
from .identify import STRUCTURAL_RTOL

__all__ = ["START_STD", "STD_RANGE", "NOISE_FLOOR", "Groups", "Posterior", "posterior"]

#: Where the fixed point starts (m, rad): the size of the deformations poecal is meant for.
START_STD = (5e-3, 1e-2)
#: The scales a group may take (m or rad): a prior tighter than 1 nm or looser than 1 m is a fit gone wrong.
STD_RANGE = (1e-9, 1.0)
#: The noise is never taken below this fraction of the stated: residuals that vanish (a noise-free simulation,
#: or data that cannot tell any model apart) must not make rounding-level Jacobians look informative.
NOISE_FLOOR = 1e-6


@dataclass(frozen=True)
class Groups:
    """Which prior std each parameter takes: ``factor[k] * std[index[k]]`` (``names``: the groups')."""

    index: np.ndarray
    names: tuple[str, ...]
    factor: np.ndarray  # per parameter: its std over its group's

    @classmethod
    def make(cls, kind: str, param_names, length_m: float = LEVER_M) -> "Groups":
        """``tied``: one scale, rotations at ``length_m`` (1 rad counts as ``length_m`` metres);
        ``component``: translations and rotations apart; ``joint``: one tied scale per joint origin.

        >>> g = Groups.make("tied", ["hip.wx", "hip.vz"])
        >>> g.names, g.expand([0.002])
        (('metre_equivalent',), array([0.004, 0.002]))
        >>> Groups.make("component", ["hip.wx", "hip.vz"]).index
        array([1, 0])
        """
        rot = is_rotation(param_names)
        lever = np.where(rot, 1.0 / length_m, 1.0)
        if kind == "tied":
            return cls(np.zeros(len(param_names), int), ("metre_equivalent",), lever)
        if kind == "component":
            return cls(rot.astype(int), ("translation", "rotation"), np.ones(len(param_names)))
        if kind == "joint":
            blocks = [n.rsplit(".", 1)[0] for n in param_names]
            names = tuple(dict.fromkeys(blocks))
            return cls(np.array([names.index(b) for b in blocks]), names, lever)
        raise ValueError(f"unknown prior groups {kind!r}")

    def start(self) -> np.ndarray:
        return np.array([START_STD[1] if n == "rotation" else START_STD[0] for n in self.names])

    def expand(self, std) -> np.ndarray:
        """Per-parameter std from per-group std."""
        return np.asarray(std, float)[self.index] * self.factor

    def of(self, trans_m: float, rot_rad: float) -> np.ndarray:
        """Per-group std of a prior given as a translation and a rotation std (a tied group takes the
        translation's; its rotations then follow from the lever)."""
        return np.array([rot_rad if n == "rotation" else trans_m for n in self.names])


@dataclass(frozen=True, eq=False)
class Posterior:
    """The linear-Gaussian posterior at one linearisation: hyperparameters, mean and covariance of ``d``."""

    std: np.ndarray  # (G,) prior std per group
    noise_scale: float  # s: factor on the stated noise
    mean: np.ndarray  # (P,) posterior mean of d
    covariance: np.ndarray  # (P, P) of d
    log_evidence: float
    effective: np.ndarray  # (G,) gamma: parameters of each group the data determine
    singular_values: np.ndarray  # of J S^(1/2) (whitened, prior-scaled)
    directions: np.ndarray  # (P, k) the right singular vectors, prior-scaled coordinates u = d / tau
    iterations: int
    rows: float  # n: the residual rows' degrees of freedom

    def shrinkage(self) -> np.ndarray:
        """Per direction, the share of its prior variance the data remove: ``sigma^2 / (sigma^2 + s^2)``."""
        s2 = self.noise_scale**2
        return self.singular_values**2 / (self.singular_values**2 + s2)


def _posterior_u(Au: np.ndarray, yc: np.ndarray, s2: float, svd=None, t: float = 1.0):
    """SVD-based posterior in u = d / tau coordinates: (U, sigma, V, c, mean_u, diag of cov_u). With one
    prior group the SVD of ``A diag(factor)`` is computed once: ``A diag(tau) = t A diag(factor)``."""
    U, sig, Vt = linalg.svd(Au, full_matrices=False) if svd is None else svd
    # directions relative poses cannot see are exactly uninformative, not informative at the rounding level
    sig = np.where(sig > STRUCTURAL_RTOL * sig.max(initial=0.0), sig * t, 0.0)
    c = U.T @ yc
    f = sig / (sig**2 + s2)
    mean_u = Vt.T @ (f * c)
    # cov_u = V diag(s2 / (sig^2 + s2)) V^T + (I - V V^T)
    shrink = sig**2 / (sig**2 + s2)
    diag_u = 1.0 - ((Vt.T**2) * shrink[None, :]).sum(1)
    return U, sig, Vt, c, mean_u, diag_u


def posterior(A: np.ndarray, yc: np.ndarray, rho2: float, rows: float, groups: Groups,
              std: np.ndarray | None = None, noise_scale: float | None = None, fit_std: bool = True,
              fit_noise: bool = True, max_iterations: int = 200, tol: float = 1e-8,
              fixed: tuple[int, ...] = ()) -> Posterior:
    """The posterior of ``y = J d + e`` given in square-root form (``A^T A = J^T J``, ``A^T yc = J^T y``,
    ``|y|^2 = |yc|^2 + rho2``, ``rows`` residual degrees of freedom), with the prior std and noise scale
    maximising the evidence (those not fitted, and the groups in ``fixed``, stay as given).

    >>> rng = np.random.default_rng(0)
    >>> J = rng.normal(size=(400, 4)); d = np.array([0.002, -0.001, 0.003, 0.0])
    >>> y = J @ d + 1e-4 * rng.normal(size=400)
    >>> post = posterior(J, y, 0.0, 400.0, Groups(np.zeros(4, int), ("translation",), np.ones(4)))
    >>> np.round(post.mean * 1e3, 1) + 0.0, round(post.noise_scale * 1e4, 2)
    (array([ 2., -1.,  3.,  0.]), 1.05)
    """
    G = len(groups.names)
    std = groups.start() if std is None else np.asarray(std, float).copy()
    s = 1.0 if noise_scale is None else float(noise_scale)
    P_all = A.shape[1]
    # parameters the data cannot see at all (zero columns: a chain's first link) keep exactly their prior
    col = np.linalg.norm(A, axis=0)
    seen = col > STRUCTURAL_RTOL * max(col.max(initial=0.0), 1e-300)
    groups_all = groups
    A = A[:, seen]
    groups = Groups(groups.index[seen], groups.names, groups.factor[seen])
    P = A.shape[1]
    log_std, log_s = np.log(std), np.log(s)
    # one group: the SVD of A diag(factor) serves every scale (the singular values scale with it)
    base = linalg.svd(A * groups.factor[None, :], full_matrices=False) if G == 1 else None

    def solve_u(tau, s2):
        if base is not None:
            return _posterior_u(None, yc, s2, base, float(std[0]))
        return _posterior_u(A * tau[None, :], yc, s2)

    it = 0
    for it in range(1, max_iterations + 1):
        tau = groups.expand(std)
        s2 = max(s * s, 1e-300)
        _, sig, Vt, c, mean_u, diag_u = solve_u(tau, s2)
        mean = tau * mean_u
        gamma_k = np.clip(1.0 - diag_u, 0.0, 1.0)
        gamma = np.bincount(groups.index, gamma_k, minlength=G)
        if fit_std:
            m2 = np.bincount(groups.index, (mean / groups.factor) ** 2, minlength=G)
            ok = (gamma > 1e-3) & ~np.isin(np.arange(G), fixed)  # a group the data do not inform keeps its std
            std = np.where(ok, np.sqrt(np.clip(m2 / np.maximum(gamma, 1e-300), STD_RANGE[0] ** 2,
                                               STD_RANGE[1] ** 2)), std)
        if fit_noise:
            resid = float(np.sum((yc - A @ mean) ** 2)) + rho2
            dof = max(rows - float(gamma.sum()), 1.0)
            s = max(float(np.sqrt(max(resid, 0.0) / dof)), NOISE_FLOOR)
        new_std, new_s = np.log(std), np.log(max(s, 1e-300))
        done = np.max(np.abs(new_std - log_std), initial=0.0) < tol and abs(new_s - log_s) < tol
        log_std, log_s = new_std, new_s
        if done:
            break
    tau = groups.expand(std)
    s2 = max(s * s, 1e-300)
    U, sig, Vt, c, mean_u, diag_u = solve_u(tau, s2)
    V = Vt.T
    cov_u = (V * (s2 / (sig**2 + s2))[None, :]) @ V.T + (np.eye(P) - V @ V.T)
    mean = np.zeros(P_all)
    mean[seen] = tau * mean_u
    tau_all = groups_all.expand(std)
    cov = np.diag(tau_all**2)
    cov[np.ix_(seen, seen)] = tau[:, None] * cov_u * tau[None, :]
    V_all = np.zeros((P_all, V.shape[1]))
    V_all[seen] = V
    gamma = np.bincount(groups.index, np.clip(1.0 - diag_u, 0.0, 1.0), minlength=G)
    # |y|^2 - y^T J M^-1 J^T y, as a sum of non-negative terms (no cancellation at any noise level)
    quad = (rho2 + float(np.sum((yc - U @ c) ** 2)) + float(np.sum((s2 / (sig**2 + s2)) * c**2))) / s2
    log_ev = -0.5 * (rows * np.log(2 * np.pi * s2) + float(np.sum(np.log1p(sig**2 / s2))) + quad)
    return Posterior(std, s, mean, cov, float(log_ev), gamma, sig, V_all, it, float(rows))
