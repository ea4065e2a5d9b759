"""Least-squares calibration of the local-POE link twists (paper sections II-E and III-B).

Solvers, all over the same whitened relative-pose residuals of both legs and one parameter vector:

- ``gn``: Gauss-Newton with the paper's damping (eq. 28: ``(J^T J + sigma D) dx = -J^T r`` with
  ``sigma = 0.01 lambda_min^+(J^T J)``; ``D = I``, or inversely proportional to link length), minimum-norm
  steps in the identified subspace, and step halving when the cost would rise.
- ``lm``: Levenberg-Marquardt (adaptive damping, accepted steps only), same subspace.
- ``ipopt``: IPOPT through ``casadi.nlpsol`` with a Gauss-Newton Hessian (``hess_lag = J^T J``), box bounds
  around nominal and a Tikhonov prior toward nominal; cost and gradient come from the same numeric residuals
  as Gauss-Newton's (compiled kernels, anchors by variable projection) through a ``casadi.Callback``.

Directions the data cannot identify (see :mod:`poecal.identify`) are never moved: steps live in the identified
subspace (with a prior, the prior's rows count as data). Robust losses (Huber, Cauchy) by iteratively
reweighted least squares on each pair's whitened residual norm, scaled by a robust estimate of the noise.

Anchored observations (``Observations.groups``; per-pose odometry noise) are fitted against one unknown pose
per group, by variable projection: at each parameter vector the anchors are solved for exactly (a small
Gauss-Newton per group), and the Jacobian is projected onto the complement of the anchors' columns, so that
Gauss-Newton on the parameters alone takes the steps, and identifiability and covariance see the information,
of the joint problem with the anchors eliminated (its Schur complement).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from typing import Callable, Mapping

import casadi as cs
import numpy as np
import pandas as pd

from . import compiled, identify, lie, residual
from .chain import Model
from .errors import InputError, SolveError

SOLVERS = ("gn", "lm", "ipopt")
LOSSES = ("l2", "huber", "cauchy")
HUBER_K, CAUCHY_K = 1.345, 2.3849  # 95 % efficiency at the normal distribution
MEDIAN_CHI6 = 0.94418  # median of sqrt(chi2_6 / 6): per-component RMS of a 6-vector of unit normals


@dataclass(frozen=True)
class Settings:
    solver: str = "gn"
    sigma_rot_rad: float = 1e-4  # measurement std per rotation component of a residual
    sigma_trans_m: float = 2e-4  # per translation component
    bounds: tuple[float, float] | None = None  # (trans_m, rot_rad): |p - nominal| box
    prior: tuple[float, float] | None = None  # (trans_m, rot_rad): std of a Gaussian prior at nominal
    loss: str = "l2"
    max_std: float = identify.DEFAULT_MAX_STD
    damping_matrix: str = "identity"  # identity | link_length
    max_iterations: int = 50
    tolerance: float = 1e-12  # relative cost decrease and step size (metre-equivalent) to stop
    irls_iterations: int = 10
    compiled: bool = True  # use the compiled per-pair kernel (poecal.compiled) when a C compiler exists
    adaptive_noise: bool = True  # re-estimate the noise scale from the residuals and re-choose the rank
    noise_rounds: int = 16

    def __post_init__(self):
        if self.solver not in SOLVERS:
            raise InputError(f"unknown solver {self.solver!r}; use one of {', '.join(SOLVERS)}")
        if self.loss not in LOSSES:
            raise InputError(f"unknown loss {self.loss!r}; use one of {', '.join(LOSSES)}")
        if self.damping_matrix not in ("identity", "link_length"):
            raise InputError(f"unknown damping matrix {self.damping_matrix!r}; use identity or link_length")
        if self.bounds is not None and self.solver != "ipopt":
            raise InputError("bounds need --solver ipopt (Gauss-Newton and LM are unconstrained)")
        for name, v in (("bounds", self.bounds), ("prior", self.prior)):
            if v is not None and not (v[0] > 0 and v[1] > 0):
                raise InputError(f"{name} must be positive (mm, mrad), got {v}")


@dataclass(frozen=True, eq=False)
class Observations:
    """Measurement pairs per chain of a model: ``{chain name: (q_a (N, n), q_b (N, n), dg (N, 4, 4))}``, and
    optionally per-pair weights ``{chain name: (N,)}``, the inverse of each pair's noise variance relative to
    the assumed std (a span pair of k frame-to-frame increments carries k increments' noise: weight 1/k)."""

    pairs: Mapping[str, tuple[np.ndarray, np.ndarray, np.ndarray]]
    weights: Mapping[str, np.ndarray] | None = None
    # anchored chains: {chain name: (N,) group ids}; the pairs of a group share frame a (q_a, dg = T_a^-1 T_b)
    # and each is one frame b measured in the group's frame, fitted against one unknown pose of that frame
    groups: Mapping[str, np.ndarray] | None = None

    @classmethod
    def from_poses(cls, poses: Mapping[str, tuple[np.ndarray, np.ndarray]],
                   groups: Mapping[str, np.ndarray] | None = None) -> "Observations":
        """Anchored observations from measured tool poses: ``{chain: (q (N, n), T (N, 4, 4))}``, each pose in
        the frame of its group (a tracker, one support phase's world), whose pose relative to the chain's base
        is unknown and fitted. Without ``groups`` all poses of a chain share one frame (a fixed-base arm
        measured by one tracker). Pose noise is taken per pose, independent (``T e^[e]``).

        >>> import numpy as np
        >>> q, T = np.zeros((3, 2)), np.tile(np.eye(4), (3, 1, 1))
        >>> Observations.from_poses({"arm": (q, T)}).counts
        {'arm': 3}
        """
        pairs, out_groups = {}, {}
        for name, (q, T) in poses.items():
            q, T = np.atleast_2d(np.asarray(q, float)), np.asarray(T, float).reshape(-1, 4, 4)
            if q.shape[0] != T.shape[0]:
                raise InputError(f"chain {name!r}: {q.shape[0]} postures but {T.shape[0]} poses")
            bad = np.flatnonzero(~(np.isfinite(q).all(1) & np.isfinite(T).all((1, 2))))
            if bad.size:
                raise InputError(f"chain {name!r}: NaN or inf in pose/posture {bad[0]} ({bad.size} in all); "
                                 "drop those samples")
            g = np.zeros(q.shape[0], np.int64) if groups is None or name not in groups else np.asarray(groups[name])
            if g.shape != (q.shape[0],):
                raise InputError(f"chain {name!r}: one group id per pose expected, got shape {g.shape}")
            _, first, index = np.unique(g, return_index=True, return_inverse=True)
            ref = first[index]  # each pose's group's first pose
            pairs[name] = (q[ref], q, np.linalg.inv(T[ref]) @ T)
            out_groups[name] = g
        return cls(pairs, None, out_groups)

    @property
    def counts(self) -> dict[str, int]:
        return {k: int(v[0].shape[0]) for k, v in self.pairs.items()}

    @property
    def total(self) -> int:
        return sum(self.counts.values())


@dataclass(frozen=True, eq=False)
class Result:
    params: np.ndarray
    status: str  # converged | max_iterations | stalled
    iterations: int
    history: pd.DataFrame
    identifiability: identify.Identifiability
    covariance: np.ndarray
    std: np.ndarray  # per parameter; NaN where not identifiable
    sigma_scale: float  # a-posteriori factor on the assumed noise (reduced chi-square, square root)
    pair_weights: np.ndarray  # robust weights of the pairs, chain by chain in Observations order
    wall_time_s: float
    solver: str
    cost_initial: float
    cost_final: float
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    extra: dict = field(default_factory=dict)


# ----------------------------------------------------------------------------------------------------------------
# the stacked problem


class _Problem:
    """Whitened residuals and Jacobians of all chains at a parameter vector (plus prior rows)."""

    def __init__(self, model: Model, obs: Observations, settings: Settings):
        unknown = [k for k in obs.pairs if k not in model.chains]
        if unknown:
            raise InputError(f"observations for unknown chains {unknown}; the model has {list(model.chains)}")
        self.model, self.obs, self.settings = model, obs, settings
        self.w = residual.weights(settings.sigma_rot_rad, settings.sigma_trans_m)
        self.nominal = model.nominal.copy()
        self.P = model.n_params
        rot = np.array([n.rsplit(".", 1)[1].startswith("w") for n in model.param_names])
        if settings.prior is not None:
            trans_m, rot_rad = settings.prior
            self.prior_w = np.where(rot, 1 / rot_rad, 1 / trans_m)
        else:
            self.prior_w = None
        if obs.weights is None:
            self.base_w = np.ones(obs.total)
        else:
            self.base_w = np.concatenate([np.broadcast_to(np.asarray(obs.weights.get(k, 1.0), float),
                                                          (v[0].shape[0],)) for k, v in obs.pairs.items()])
            if self.base_w.shape != (obs.total,) or not np.all(self.base_w > 0):
                raise InputError("pair weights must be positive, one per pair")
        self.robust_w = np.ones(obs.total)
        self.rows = {}  # chain name -> slice of its pairs in the stacked order
        offset = 0
        for name, v in obs.pairs.items():
            self.rows[name] = slice(offset, offset + v[0].shape[0])
            offset += v[0].shape[0]
        self.anchored = {}  # chain name -> (group index per pair (N,), group sizes (G,))
        self.anchors = {}  # chain name -> current anchor poses (G, 4, 4), a warm start for the next fit
        for name, g in (obs.groups or {}).items():
            if name not in obs.pairs:
                raise InputError(f"groups for chain {name!r}, which has no pairs")
            g = np.asarray(g)
            if g.shape != (obs.pairs[name][0].shape[0],):
                raise InputError(f"groups of chain {name!r}: one id per pair expected, got shape {g.shape}")
            if g.size == 0:
                continue
            _, first, index, sizes = np.unique(g, return_index=True, return_inverse=True, return_counts=True)
            qa, qb, dg = obs.pairs[name]
            chain = model.chains[name]
            # start: each group's frame where its first pair puts it at nominal, A = T g(q)^-1
            self.anchors[name] = dg[first] @ np.linalg.inv(chain.fk(qb[first], self.nominal))
            self.anchored[name] = (index, sizes)

    @property
    def pair_w(self) -> np.ndarray:
        return self.base_w * self.robust_w

    def _anchored_raw(self, name, p, jacobian: bool):
        """Residuals of an anchored chain at the anchors that minimise its cost for ``p``, and the Jacobian
        projected onto the complement of the anchors' columns (variable projection), both unwhitened."""
        _, qb, dg = self.obs.pairs[name]
        chain = self.model.chains[name]
        index, sizes = self.anchored[name]
        G = sizes.size
        sw = self.w[None, :] * np.sqrt(self.pair_w[self.rows[name]])[:, None]  # (N, 6) whitening
        A = self.anchors[name]
        if self.settings.compiled:
            E, B = (np.asarray(x) for x in compiled.factor_function(chain)(p))

        def frames(A, with_params):
            if self.settings.compiled:
                r, J_A, J_d = compiled.evaluate_anchored(chain, qb, dg, A[index], E)
                return r, J_A, ((J_d.reshape(-1, B.shape[0]) @ B).reshape(r.shape[0], 6, -1) if with_params else None)
            return residual.anchored_residuals(chain, qb, dg, A[index], p, jacobian=with_params)

        def group_sum(X, Y):  # sum over each group's frames of X^T Y (whitened 6-row blocks)
            out = np.zeros((G, X.shape[2], Y.shape[2]))
            np.add.at(out, index, np.einsum("nki,nkj->nij", X, Y))
            return out

        cheap_jacobian = jacobian and self.settings.compiled  # the kernel returns J_delta anyway
        for _ in range(30):
            r, J_A, J_p = frames(A, cheap_jacobian)
            JAw = J_A * sw[:, :, None]
            d = -np.linalg.solve(group_sum(JAw, JAw), group_sum(JAw, (r * sw)[:, :, None]))[:, :, 0]
            if not np.all(np.isfinite(d)):
                raise SolveError(f"the anchor poses of chain {name!r} became non-finite")
            if np.abs(d).max() < 1e-13:
                self.anchors[name] = A  # the warm start for the next evaluation
                break
            A = A @ np.asarray(lie.exp(d)).reshape(-1, 4, 4)
        else:
            r, J_A, J_p = frames(A, cheap_jacobian)  # the last update moved the anchors: evaluate there
        if not jacobian:
            return r, None
        if J_p is None:
            r, J_A, J_p = frames(A, True)
        JAw, Jpw = J_A * sw[:, :, None], J_p * sw[:, :, None]
        # (G, 6, P): the anchors' least-squares response to each parameter
        X = np.linalg.solve(group_sum(JAw, JAw), group_sum(JAw, Jpw))
        J_red = Jpw - np.einsum("nki,nij->nkj", JAw, X[index])
        return r, J_red / sw[:, :, None]

    def _raw(self, p, jacobian: bool):
        """Unwhitened residuals (N, 6) of all pairs (chains in order) and, if asked, Jacobians (N, 6, P)."""
        rs, Js = [], []
        for name, (qa, qb, dg) in self.obs.pairs.items():
            if qa.shape[0] == 0:
                continue
            chain = self.model.chains[name]
            if name in self.anchored:
                r, J = self._anchored_raw(name, p, jacobian)
            elif self.settings.compiled:
                if jacobian:
                    r, J = compiled.residuals(chain, qa, qb, dg, p)
                else:  # the kernel's Jacobian is nearly free; the VM's residual alone is 20x slower
                    E, _ = compiled.factor_function(chain)(p)
                    r, _ = compiled.evaluate_kernel(chain, qa, qb, dg, np.asarray(E))
            elif jacobian:
                r, J = residual.relative_residuals(chain, qa, qb, dg, p)
            else:
                r = residual.relative_residuals(chain, qa, qb, dg, p, jacobian=False)
            rs.append(r)
            if jacobian:
                Js.append(J)
        return np.concatenate(rs), (np.concatenate(Js) if jacobian else None)

    def residuals(self, p, jacobian=True):
        r, J = self._raw(p, jacobian)
        sw = np.sqrt(self.pair_w)
        r_flat = (r * self.w[None, :] * sw[:, None]).reshape(-1)
        J_flat = None
        if jacobian:
            J_flat = (J * self.w[None, :, None] * sw[:, None, None]).reshape(-1, self.P)
        if self.prior_w is not None:
            r_flat = np.r_[r_flat, (p - self.nominal) * self.prior_w]
            if jacobian:
                J_flat = np.vstack([J_flat, np.diag(self.prior_w)])
        return r_flat, J_flat

    def cost(self, p) -> float:
        r, _ = self.residuals(p, jacobian=False)
        return 0.5 * float(r @ r)

    def pair_norms(self, p) -> np.ndarray:
        """Per-pair RMS whitened residual component, in units of that pair's expected noise (base weights
        applied, robust weights not)."""
        r, _ = self._raw(p, jacobian=False)
        u = np.sqrt(((r * self.w[None, :]) ** 2).mean(1) * self.base_w)
        for name, (index, sizes) in self.anchored.items():
            # a group of n frames spends 6 of its 6n degrees of freedom on its anchor
            n = sizes[index].astype(float)
            u[self.rows[name]] *= np.sqrt(n / np.maximum(n - 1, 1))
        return u

    def errors(self, p) -> tuple[float, float]:
        """Mean relative position (mm) and orientation (mrad) errors; from the residuals, since
        ``dg_n = exp(-r) dg_a`` and the orientation error is ``|r_omega|``."""
        r, _ = self._raw(p, jacobian=False)
        dg = np.concatenate([v[2] for v in self.obs.pairs.values() if v[0].shape[0]])
        keep = np.ones(r.shape[0], bool)
        for name in self.anchored:  # the pairs' own relative residuals, not the frames' anchored ones
            qa, qb, _ = self.obs.pairs[name]
            rows = self.rows[name]
            r[rows] = residual.relative_residuals(self.model.chains[name], qa, qb, dg[rows], p, jacobian=False)
            keep[rows] = np.any(qa != qb, axis=1)  # a group's first frame paired with itself says nothing
        dg_n = np.asarray(lie.exp(-r)).reshape(-1, 4, 4) @ dg
        pos = (np.linalg.norm(dg[:, :3, 3] - dg_n[:, :3, 3], axis=1) * 1e3)[keep]
        rot = (np.linalg.norm(r[:, :3], axis=1) * 1e3)[keep]
        if pos.size == 0:
            return 0.0, 0.0
        return float(pos.mean()), float(rot.mean())


def _robust_weights(u: np.ndarray, loss: str) -> np.ndarray:
    if loss == "huber":
        return np.where(u <= HUBER_K, 1.0, HUBER_K / np.maximum(u, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (u / CAUCHY_K) ** 2)
    return np.ones_like(u)


# ----------------------------------------------------------------------------------------------------------------
# Gauss-Newton / Levenberg-Marquardt in the identified subspace


def _damping_matrix(model: Model, kind: str, scale: np.ndarray) -> np.ndarray:
    """Diagonal D in scaled (metre-equivalent) units."""
    if kind == "identity":
        return np.ones(model.n_params)
    lengths = np.linalg.norm(model.nominal.reshape(-1, 6)[:, 3:], axis=1)
    d = 1.0 / np.maximum(np.repeat(lengths, 6), 0.01)  # inversely proportional to link length
    return d / d.mean()


def _subspace_step(J, r, scale, B_s, D: np.ndarray, lam: float | None = None):
    """Minimum-norm damped step in the identified subspace: returns dp (parameter units), the predicted
    decrease of the cost, and the damping used (the paper's sigma when ``lam`` is None, else LM's)."""
    Js = J / scale[None, :]
    JB = Js @ B_s  # (m, k)
    H = JB.T @ JB
    g = JB.T @ r
    if lam is None:  # the paper's sigma = 0.01 lambda_min^+(J^T J)
        ev = np.linalg.eigvalsh(H)
        pos = ev[ev > 0]
        lam = 0.01 * (pos.min() if pos.size else 1e-8)
    Dk = B_s.T @ (D[:, None] * B_s)
    z = -np.linalg.solve(H + lam * Dk, g)
    dp = (B_s @ z) / scale
    predicted = -(g @ z + 0.5 * z @ H @ z)  # decrease of the quadratic model of 0.5 |r|^2
    return dp, predicted, lam


def _row_space(J, names, settings, noise):
    """The identified directions of J at the current iterate (orthonormal, scaled units): curvature can make a
    direction that is invisible at the nominal geometry visible near the solution, and the reverse."""
    a = identify.analyse(J, names, settings.max_std, sigma_scale=noise, details=False)
    return a.basis * a.scale[:, None]


def _gauss_newton(prob: _Problem, p0, scale, settings, history, noise, lm=False):
    """Truncated-SVD Gauss-Newton / LM: each step in the identified directions of the current Jacobian, so that
    the iterates reach the exact fit of a curved problem while no unidentified direction receives a step."""
    D = _damping_matrix(prob.model, settings.damping_matrix, scale)
    names = prob.model.param_names
    p = p0.copy()
    r, J = prob.residuals(p)
    cost = 0.5 * r @ r
    status, it = "max_iterations", 0
    lam = None
    if lm:
        Js = J / scale[None, :]
        lam = 1e-3 * float(np.max(np.sum(Js * Js, axis=0)))
    for it in range(1, settings.max_iterations + 1):
        B_s = _row_space(J, names, settings, noise)
        if B_s.shape[1] == 0:
            status = "converged"
            break
        dp, predicted, _ = _subspace_step(J, r, scale, B_s, D, lam)
        step = 1.0
        accepted = False
        for _ in range(30 if not lm else 1):
            p_try = p + step * dp
            r_try, _ = prob.residuals(p_try, jacobian=False)
            c_try = 0.5 * r_try @ r_try
            if np.isfinite(c_try) and c_try <= cost * (1 + 1e-15):
                accepted = True
                break
            step *= 0.5
        if lm:
            if accepted:
                rho = (cost - c_try) / max(predicted, 1e-300)
                lam = lam * max(1 / 3, 1 - (2 * rho - 1) ** 3)
            else:
                lam = lam * 4
                if not np.isfinite(c_try):
                    raise SolveError("Levenberg-Marquardt diverged: the residuals became non-finite")
                if predicted <= 1e3 * np.finfo(float).eps * max(cost, 1.0):
                    status = "converged"  # nothing left to gain at any damping
                    break
                if lam > 1e20:
                    status = "stalled"
                    break
                continue
        if not accepted:
            if not np.isfinite(c_try):
                raise SolveError("Gauss-Newton diverged: the residuals became non-finite")
            # at the floor of rounding: the quadratic model predicts no real decrease either
            status = "converged" if predicted <= 1e3 * np.finfo(float).eps * max(cost, 1.0) else "stalled"
            break
        step_norm = float(np.linalg.norm(step * dp * scale))
        rel = (cost - c_try) / max(cost, 1e-300)
        p, cost = p_try, c_try
        r, J = prob.residuals(p)
        history.append(_hist_row(prob, it, cost, step_norm, p))
        if rel < settings.tolerance or step_norm < settings.tolerance * (1 + np.linalg.norm(p * scale)):
            status = "converged"
            break
    return p, status, it


def _hist_row(prob, it, cost, step_norm, p):
    pos, rot = prob.errors(p)
    return {"iteration": it, "cost": float(cost), "step_norm_m_equivalent": float(step_norm),
            "mean_err_pos_mm": pos, "mean_err_rot_mrad": rot}


# ----------------------------------------------------------------------------------------------------------------
# IPOPT


class _Objective(cs.Callback):
    """IPOPT's objective as a black box over the subspace coordinates z: the cost and its gradient come from
    the numeric problem (compiled kernels, anchors by variable projection), not from a second symbolic graph."""

    def __init__(self, k: int, evaluate: Callable[[np.ndarray, bool], tuple]):
        cs.Callback.__init__(self)
        self.k, self.evaluate = k, evaluate
        self.construct("poecal_cost", {"enable_fd": False})

    def get_n_in(self):
        return 1

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return cs.Sparsity.dense(self.k, 1)

    def get_sparsity_out(self, i):
        return cs.Sparsity.dense(1, 1)

    def eval(self, arg):
        return [self.evaluate(np.asarray(arg[0], float).ravel(), False)[0]]

    def has_jacobian(self):
        return True

    def get_jacobian(self, name, inames, onames, opts):
        self._gradient = _Gradient(name, self.k, self.evaluate, opts)  # held: CasADi does not own it
        return self._gradient


class _Gradient(cs.Callback):
    def __init__(self, name, k: int, evaluate, opts):
        cs.Callback.__init__(self)
        self.k, self.evaluate = k, evaluate
        self.construct(name, opts)

    def get_n_in(self):
        return 2  # z and the objective's (unused) nominal output

    def get_n_out(self):
        return 1

    def get_sparsity_in(self, i):
        return cs.Sparsity.dense(self.k, 1) if i == 0 else cs.Sparsity.dense(1, 1)

    def get_sparsity_out(self, i):
        return cs.Sparsity.dense(1, self.k)

    def eval(self, arg):
        return [self.evaluate(np.asarray(arg[0], float).ravel(), True)[1].reshape(1, -1)]


def _ipopt(prob: _Problem, p0, B_s, scale, settings: Settings, history, grad_ref: float | None = None):
    """IPOPT in the subspace ``p = p0 + B z``: cost and gradient from the numeric problem through a callback,
    the Gauss-Newton Hessian at p0 held constant (the caller re-centres), box bounds as linear constraints."""
    model, obs = prob.model, prob.obs
    k = B_s.shape[1]
    if k == 0:
        return p0.copy(), "converged", 0, None, grad_ref
    B = B_s / scale[:, None]  # parameter-unit directions
    # IPOPT's tolerances are absolute: scale the cost to a per-residual mean (O(1) at a good fit)
    obj_scale = 1.0 / max(1, 6 * obs.total)
    r0, J0 = prob.residuals(p0)
    JB = J0 @ B
    Hz = obj_scale * (JB.T @ JB)
    last: dict = {}

    def evaluate(z, with_gradient):
        # IPOPT asks for the cost and the gradient at the same point: one evaluation serves both
        if last.get("z") is not None and np.array_equal(last["z"], z) and (last["g"] is not None
                                                                           or not with_gradient):
            return last["f"], last["g"]
        try:
            r, J = prob.residuals(p0 + B @ z, jacobian=with_gradient)
        except SolveError:  # e.g. anchors that do not settle at a wild trial point: IPOPT backtracks on NaN
            return float("nan"), np.full(k, np.nan)
        g = obj_scale * (B.T @ (J.T @ r)) if with_gradient else None
        last.update(z=z.copy(), f=obj_scale * 0.5 * float(r @ r), g=g)
        return last["f"], g

    if grad_ref is None:
        grad_ref = float(np.abs(obj_scale * (B.T @ (J0.T @ r0))).max())
    tol_ref = max(grad_ref, 1e-300)
    z = cs.MX.sym("z", k)
    objective = _Objective(k, evaluate)
    nlp = {"x": z, "f": objective(z)}
    lbg = ubg = None
    if settings.bounds is not None:
        lb, ub = _box(model, settings.bounds)
        nlp["g"] = cs.DM(B) @ z
        lbg, ubg = lb - p0, ub - p0
    lam_f = cs.MX.sym("lam_f")
    lam_g = cs.MX.sym("lam_g", nlp["g"].shape[0] if "g" in nlp else 0)
    hess = cs.Function("gn_hessian", [z, cs.MX.sym("p", 0), lam_f, lam_g], [cs.triu(lam_f * cs.DM(Hz))],
                       ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])
    opts = {"hess_lag": hess, "ipopt.print_level": int(os.environ.get("POECAL_IPOPT_PRINT", 0)), "ipopt.sb": "yes",
            "print_time": False,
            # the gradient at the start is the yardstick: rounding floors the gradient near 1e-9 of it
            "ipopt.tol": 1e-8 * tol_ref, "ipopt.acceptable_tol": 1e-6 * tol_ref, "ipopt.acceptable_iter": 3,
            "ipopt.max_iter": max(settings.max_iterations, 100),
            "ipopt.mu_strategy": "adaptive",
            # the Gauss-Newton Hessian varies slowly: evaluate it once per solve (the outer loop re-centres)
            "ipopt.hessian_constant": "yes", "ipopt.jac_d_constant": "yes", "ipopt.jac_c_constant": "yes",
            "ipopt.bound_relax_factor": 0.0}  # bounds exactly as given, not relaxed by 1e-8
    solver = cs.nlpsol("poecal_ipopt", "ipopt", nlp, opts)
    args = {"x0": np.zeros(k)}
    if lbg is not None:
        args.update(lbg=lbg, ubg=ubg)
    sol = solver(**args)
    stats = solver.stats()
    zs = np.asarray(sol["x"]).ravel()
    p_final = p0 + B @ zs
    status = "converged" if stats["success"] else ("max_iterations" if "Maximum" in stats["return_status"]
                                                    else "stalled")
    history.append(_hist_row(prob, int(stats["iter_count"]), prob.cost(p_final),
                             float(np.linalg.norm(B_s @ zs)), p_final))
    return p_final, status, int(stats["iter_count"]), stats["return_status"], grad_ref


def _box(model: Model, bounds) -> tuple[np.ndarray, np.ndarray]:
    trans_m, rot_rad = bounds
    rot = np.array([n.rsplit(".", 1)[1].startswith("w") for n in model.param_names])
    half = np.where(rot, rot_rad, trans_m)
    return model.nominal - half, model.nominal + half


# ----------------------------------------------------------------------------------------------------------------
# the calibration


def _noise_scale(prob: _Problem, p) -> float:
    """A-posteriori factor on the assumed noise std, robust to outliers: the median per-pair RMS whitened
    residual over its value for unit Gaussian noise (equals sqrt of the reduced chi-square for clean data)."""
    u = prob.pair_norms(p)
    return float(np.clip(np.median(u) / MEDIAN_CHI6, 1e-12, 1e12))


def _fit(prob: _Problem, p, ident, settings: Settings, history, noise: float, progress) -> tuple:
    """One fit at a fixed noise scale: robust reweighting rounds around the chosen solver."""
    model, obs = prob.model, prob.obs
    B_s = ident.basis * ident.scale[:, None]  # orthonormal in scaled units
    scale = ident.scale
    status, iterations, ipopt_status = "converged", 0, None
    rounds = settings.irls_iterations if settings.loss != "l2" else 1
    for rnd in range(rounds):
        if settings.loss != "l2":
            u = prob.pair_norms(p)
            s_hat = np.median(u) / MEDIAN_CHI6
            new_w = _robust_weights(u / max(s_hat, 1e-300), settings.loss)
            if rnd > 0 and np.max(np.abs(new_w - prob.robust_w)) < 1e-6:
                break
            prob.robust_w = new_w
        if progress:
            progress(f"{settings.solver}: {'robust round ' + str(rnd + 1) + ', ' if rounds > 1 else ''}"
                     f"{obs.total} pairs, {ident.rank} identified directions")
        if settings.solver in ("gn", "lm"):
            p, status, it = _gauss_newton(prob, p, scale, settings, history, noise, lm=settings.solver == "lm")
            iterations += it
        else:  # IPOPT in a fixed subspace; re-centred on the current row space until it stops moving
            B_k, g_ref = B_s, None
            for _ in range(5):
                p_new, status, it, ipopt_status, g_ref = _ipopt(prob, p, B_k, scale, settings, history, g_ref)
                iterations += it
                moved = float(np.linalg.norm((p_new - p) * scale))
                p = p_new
                if moved < 1e-10 or status != "converged":
                    break
                B_k = _row_space(prob.residuals(p)[1], model.param_names, settings, noise)
    return p, status, iterations, ipopt_status


def calibrate(model: Model, obs: Observations, settings: Settings = Settings(),
              progress: Callable[[str], None] | None = None) -> Result:
    """Fit the model's parameters to the observations; returns the calibrated parameters and diagnostics.

    The noise std of ``settings`` is a starting guess: after each fit the residuals give an a-posteriori
    scale (square root of the reduced chi-square), with which the identified directions are chosen again,
    until the rank and the scale settle. Cleaner data than assumed thus identifies more directions, noisier
    data fewer; the reported std uses the final scale.
    """
    t0 = time.perf_counter()
    if obs.total < 2:
        raise InputError(f"only {obs.total} measurement pair(s); a calibration needs many single-support pairs "
                         "(walk longer, check --epsilon and the support detection)")
    prob = _Problem(model, obs, settings)
    names = model.param_names
    p = model.nominal.copy()
    history: list[dict] = []
    r0, J = prob.residuals(p)
    cost0 = 0.5 * float(r0 @ r0)
    history.append(_hist_row(prob, 0, cost0, 0.0, p))
    noise, last_rank = 1.0, None
    status, iterations, ipopt_status = "converged", 0, None
    for _ in range(settings.noise_rounds if settings.adaptive_noise else 1):
        ident = identify.analyse(J, names, settings.max_std, sigma_scale=noise, details=False)
        if ident.rank == 0:
            measured = "" if last_rank is None else f" at the noise measured in the residuals ({noise:.3g} x assumed)"
            raise SolveError(f"rank 0: the {obs.total} pairs identify no parameter direction to "
                             f"{settings.max_std * 1e3:g} mm{measured}; the motion does not excite the joints or "
                             "the odometry is too noisy for these pairs (try --pairs span, a longer walk)")
        if ident.rank == last_rank and last_rank is not None:
            break
        p, status, it, ipopt_status = _fit(prob, p, ident, settings, history, noise, progress)
        iterations += it
        r, J = prob.residuals(p)
        last_rank, noise = ident.rank, _noise_scale(prob, p)  # settled when the new scale keeps the rank
    r1, J1 = prob.residuals(p)
    ident_final = identify.analyse(J1, names, settings.max_std, sigma_scale=noise)
    sigma_scale = _noise_scale(prob, p) if settings.adaptive_noise else 1.0
    cov = identify.covariance(J1, ident_final, sigma_scale)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    std = np.where(ident_final.identifiable, std, np.nan)
    hist = pd.DataFrame(history)
    hist["iteration"] = np.arange(len(hist))
    if not np.all(np.isfinite(p)):
        raise SolveError("the fit produced non-finite parameters")
    return Result(p, status, iterations, hist, ident_final, cov, std, sigma_scale, prob.robust_w.copy(),
                  time.perf_counter() - t0, settings.solver, cost0, 0.5 * float(r1 @ r1),
                  _box(model, settings.bounds) if settings.bounds else None,
                  {"ipopt_status": ipopt_status} if ipopt_status else {})
