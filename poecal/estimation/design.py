"""Experiment design: what a motion will tell about the joint origins, before the robot runs it.

For consecutive camera frames ``(q_a, q_b)`` of one support phase, the relative-pose residual's Jacobian at
the nominal model, whitened by the odometry's noise, gives the pair's Fisher information ``J^T W J``; a motion's
information ``F`` is their sum. With the calibration's Gaussian prior ``N(0, D)`` on the deviations, the
posterior covariance is ``C = (F + D^-1)^-1`` and

- the predicted RMS position error of the calibrated model on random pairs of leg configurations within the
  joint limits (far from any motion) is ``sqrt(tr(S C))``, with ``S`` the mean of ``G^T G`` over such pairs
  (``G``: the position rows of the relative pose's Jacobian), and on the pairs of a walk the same with that
  walk's ``S``: the A-optimal criteria a planner minimises;
- a direction is determined when its posterior std is below half the prior's: an eigenvalue of
  ``D^1/2 F D^1/2`` above 3 (the same rule as :func:`poecal.estimation.identify.classify`).

>>> import numpy as np
>>> F, D = np.diag([12.0, 1.0]), np.diag([1.0, 1.0])
>>> determined(F, np.diag(D))
1
>>> round(predicted_error(np.eye(2), F, np.diag(D)), 4)  # sqrt(1/13 + 1/2)
0.7596
"""

from __future__ import annotations

import functools

import casadi as cs
import numpy as np

from dataclasses import dataclass

from ..geometry import batch
from ..geometry.chain import Chain, Model, is_rotation
from . import kernel_cache, residual
from .identify import DETERMINED

__all__ = ["pair_jacobian_function", "pair_jacobian_transposed", "compiled_jacobian_transposed", "jacobian_kernel",
           "information", "symbolic_information",
           "sensitivity", "random_sensitivity", "prior_variance", "predicted_error", "determined", "a_optimal",
           "Design"]

@functools.lru_cache(maxsize=16)
def pair_jacobian_function(chain: Chain, w: tuple[float, ...]) -> cs.Function:
    """``(q_a, q_b) -> diag(w) J`` (6 x P): the whitened Jacobian of the pair's relative-pose residual at the
    chain's nominal parameters (``w`` the whitening per residual component, 1/std); symbolic in the joint
    values. Built once per chain (by identity) and noise."""
    n, P = chain.n_joints, chain.n_params
    qa, qb = cs.SX.sym("q_a", n), cs.SX.sym("q_b", n)
    p = cs.SX.sym("p", P)
    p0 = cs.DM(chain.nominal)
    dg_nominal = chain.relative_pose_sym(qa, qb, p0)  # what the robot would measure if it were nominal
    r = residual.relative_residual(chain, qa, qb, dg_nominal, p)
    J = cs.substitute(cs.jacobian(r, p), p, p0)
    return cs.Function(f"whitened_jacobian_{chain.name}", [qa, qb], [cs.diag(cs.DM(np.asarray(w, float))) @ J],
                       ["q_a", "q_b"], ["J"])


@functools.lru_cache(maxsize=16)
def pair_jacobian_transposed(chain: Chain, w: tuple[float, ...]) -> cs.Function:
    """``(q_a, q_b) -> (diag(w) J)^T`` (P x 6) of :func:`pair_jacobian_function`: what a planner's objective
    evaluates for every pair."""
    qa, qb = cs.SX.sym("q_a", chain.n_joints), cs.SX.sym("q_b", chain.n_joints)
    return cs.Function(f"whitened_jacobian_t_{chain.name}", [qa, qb], [pair_jacobian_function(chain, w)(qa, qb).T],
                       ["q_a", "q_b"], ["Jt"])


@functools.lru_cache(maxsize=16)
def compiled_jacobian_transposed(chain: Chain, w: tuple[float, ...]) -> cs.Function:
    """:func:`pair_jacobian_transposed` compiled with its reverse derivative
    (:func:`poecal.estimation.kernel_cache.compiled_function`: a TALOS leg's runs 3x faster in a planner's
    objective and its gradient than on CasADi's virtual machine)."""
    return jacobian_kernel(chain, w).load()[0]


def jacobian_kernel(chain: Chain, w: tuple[float, ...]) -> kernel_cache.Kernel:
    """:func:`compiled_jacobian_transposed`'s kernel (:func:`poecal.estimation.kernel_cache.function_kernel`)."""
    return kernel_cache.function_kernel(pair_jacobian_transposed(chain, w), reverse=True)


def information(chain: Chain, q_a: np.ndarray, q_b: np.ndarray, w) -> np.ndarray:
    """The Fisher information (P x P) of the pairs ``(q_a[k], q_b[k])`` of one chain: ``sum_k J_k^T W J_k`` as one
    BLAS product of the whitened Jacobians (:func:`compiled_jacobian_transposed`, evaluated into numpy memory)."""
    f = compiled_jacobian_transposed(chain, tuple(float(x) for x in w))
    n, P = q_a.shape[0], chain.n_params
    if n == 0:
        return np.zeros((P, P))
    rows, cols = f.sparsity_out(0).get_triplet()  # (J^T's structural nonzeros: a joint moves only its links)
    nz = np.empty((n, len(rows)))
    batch.run_mapped(f, n, (np.ascontiguousarray(q_a, float), np.ascontiguousarray(q_b, float)), [nz], shared=())
    Jw = np.zeros((n, 6, P))
    Jw[:, cols, rows] = nz
    Jw = Jw.reshape(-1, P)
    return Jw.T @ Jw


def symbolic_information(chain: Chain, Q, w):
    """The information of the consecutive rows of ``Q`` (an (N + 1) x n CasADi matrix of joint values): the
    pairs' whitened Jacobians side by side, ``[J_1^T ... J_N^T]`` (P x 6N, :func:`compiled_jacobian_transposed`),
    times their transpose, one dense product (its derivative two more)."""
    N = Q.shape[0] - 1
    Jt = compiled_jacobian_transposed(chain, tuple(float(x) for x in w)).map(
        f"jacobians_{chain.name}_{N}", "serial", N, [], [])(Q[:-1, :].T, Q[1:, :].T)
    return cs.mtimes(Jt, Jt.T)


@functools.lru_cache(maxsize=16)
def _position_jacobian_function(chain: Chain) -> cs.Function:
    qa, qb = cs.SX.sym("q_a", chain.n_joints), cs.SX.sym("q_b", chain.n_joints)
    p = cs.SX.sym("p", chain.n_params)
    dg = chain.relative_pose_sym(qa, qb, p)
    return cs.Function(f"Gpos_{chain.name}", [qa, qb, p], [cs.jacobian(dg[0:3, 3], p)])


def sensitivity(model: Model, pairs: dict[str, tuple[np.ndarray, np.ndarray]]) -> np.ndarray:
    """``S`` (P x P): the mean of ``G^T G`` over the pairs ``{chain: (q_a (N, n), q_b (N, n))}``, ``G`` the
    position rows of the relative pose's Jacobian at nominal; ``sqrt(tr(S C))`` is the RMS position error of a
    model whose deviations have covariance ``C`` on such pairs."""
    P = model.n_params
    S = np.zeros((P, P))
    count = 0
    for name, (qa, qb) in pairs.items():
        n = qa.shape[0]
        G = np.asarray(batch.mapped(_position_jacobian_function(model.chains[name]), n)(qa.T, qb.T, model.nominal))
        G = G.reshape(3, n, P).transpose(1, 0, 2)  # (n, 3, P)
        S += np.einsum("nki,nkj->ij", G, G)
        count += n
    return S / count


def random_sensitivity(model: Model, limits: dict[str, np.ndarray], n: int = 200, seed: int = 0) -> np.ndarray:
    """:func:`sensitivity` over ``n`` random pairs of configurations of each chain within its joint ``limits``
    (name -> (n_joints, 2); unbounded joints +-pi): ``sqrt(tr(S D))`` is the nominal model's RMS error under
    the prior ``D`` far from any motion."""
    rng = np.random.default_rng(seed)
    pairs = {}
    for name, chain in model.chains.items():
        lim = np.where(np.isfinite(limits[name]), limits[name], [-np.pi, np.pi])
        pairs[name] = (rng.uniform(lim[:, 0], lim[:, 1], (n, chain.n_joints)),
                       rng.uniform(lim[:, 0], lim[:, 1], (n, chain.n_joints)))
    return sensitivity(model, pairs)


def prior_variance(names, trans_std_m: float, rot_std_rad: float) -> np.ndarray:
    """(P,) the prior's variances: ``trans_std_m`` for translations, ``rot_std_rad`` for rotations."""
    return np.where(is_rotation(names), rot_std_rad, trans_std_m) ** 2


def predicted_error(S: np.ndarray, F: np.ndarray, prior_var: np.ndarray) -> float:
    """``sqrt(tr(S (F + D^-1)^-1))``: the predicted RMS random-configuration error (m)."""
    C = np.linalg.inv(F + np.diag(1.0 / prior_var))
    return float(np.sqrt(max(np.trace(S @ C), 0.0)))


def determined(F: np.ndarray, prior_var: np.ndarray) -> int:
    """How many directions the information ``F`` determines (posterior std below half the prior's)."""
    d = np.sqrt(prior_var)
    lam = np.linalg.eigvalsh(d[:, None] * F * d[None, :])
    return int(np.sum(lam > 1.0 / DETERMINED**2 - 1.0))  # posterior std 1/sqrt(1 + lam) of the prior's



def a_optimal(A, precision):
    """The A-optimal criterion ``tr(A X^-1)`` of the posterior precision ``X = F + D^-1`` (information plus the
    prior's): a float for a numpy ``X``, a CasADi expression for a symbolic one (what a planner's IPOPT
    minimises).

    >>> round(a_optimal(np.eye(2), np.diag([13.0, 2.0])), 4)  # 1/13 + 1/2
    0.5769
    """
    if isinstance(precision, (cs.SX, cs.MX)):  # tr(X^-1 A) by LAPACK's LU: 2-3x faster than inv, and its derivative
        return cs.trace(cs.solve(precision, cs.DM(A), "lapacklu"))
    return float(np.trace(A @ np.linalg.inv(precision)))


@dataclass
class Design:
    """What a sequential design accumulates: the information so far ``F`` and the criterion's pieces. The
    criterion is :func:`a_optimal` of :meth:`weighting`'s ``A`` at the precision ``F + D^-1`` plus whatever a
    candidate motion adds."""

    S: np.ndarray  # random-configuration sensitivity
    prior_var: np.ndarray
    w: np.ndarray  # whitening per residual component
    F: np.ndarray  # information so far
    S_walk: np.ndarray | None = None  # a walk's sensitivity
    walk_weight: float = 0.0

    def error_m(self) -> float:
        return predicted_error(self.S, self.F, self.prior_var)

    def walk_error_m(self) -> float:
        return predicted_error(self.S_walk, self.F, self.prior_var) if self.S_walk is not None else np.nan

    def precision(self) -> np.ndarray:
        """``F + D^-1``: the posterior precision of the design so far."""
        return self.F + np.diag(1.0 / self.prior_var)

    def criterion(self, added=None):
        """``tr(A (F + D^-1 + added)^-1)``: what the design minimises, with the information ``added`` (numpy, or
        a CasADi expression) on top of what it holds."""
        X = self.precision()
        if added is not None:
            X = cs.DM(X) + added if isinstance(added, (cs.SX, cs.MX)) else X + added
        return a_optimal(self.weighting(), X)

    def weighting(self) -> np.ndarray:
        """The criterion's matrix ``A``: ``tr(A C)`` is the squared random-configuration error relative to the
        nominal model's, plus ``walk_weight`` times the same on walking."""
        zero = np.zeros_like(self.F)
        A = self.S / predicted_error(self.S, zero, self.prior_var) ** 2
        if self.S_walk is not None and self.walk_weight > 0:
            A = A + self.walk_weight * self.S_walk / predicted_error(self.S_walk, zero, self.prior_var) ** 2
        return A

    def add(self, chain: Chain, q: np.ndarray) -> None:
        """The information of consecutive samples of a single-support segment of ``chain`` (its joint values
        ``q``, (N, n), at the camera's rate)."""
        if q.shape[0] >= 2:
            self.F = self.F + information(chain, q[:-1], q[1:], self.w)
