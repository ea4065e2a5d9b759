"""Least-squares calibration of the local-POE link twists (paper sections II-E and III-B).

Solvers, all over the same whitened relative-pose residuals of both legs and one parameter vector
(:class:`poecal.estimation.problem.Problem`, in square-root form):

- ``gn``: Gauss-Newton with the paper's damping (eq. 28: ``(J^T J + sigma D) dx = -J^T r`` with
  ``sigma = 0.01 lambda_min^+(J^T J)``; ``D = I``, or inversely proportional to link length), minimum-norm
  steps in the identified subspace, and step halving when the cost would rise.
- ``lm``: Levenberg-Marquardt (adaptive damping, accepted steps only), same subspace.
- ``ipopt``: IPOPT through ``casadi.nlpsol`` with a Gauss-Newton Hessian (``hess_lag = J^T J``), box bounds
  around nominal and a Tikhonov prior toward nominal; cost and gradient come from the same numeric residuals
  as Gauss-Newton's (compiled kernels, anchors by variable projection) through a ``casadi.Callback``.

Directions the data cannot identify (see :mod:`poecal.estimation.identify`) are never moved: steps live in the identified
subspace (with a prior, the prior's rows count as data). Robust losses (Huber, Cauchy) by iteratively
reweighted least squares on each pair's whitened residual norm, scaled by a robust estimate of the noise.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field, replace
from typing import Callable

import casadi as cs
import numpy as np

from ..errors import InputError, SolveError, option
from ..geometry.chain import Model, is_rotation
from ..options import LOSSES, SOLVERS, Settings
from . import identify
from . import prior as prior_mod
from .problem import Linearisation, Observations, Problem, Workspace

__all__ = ["SOLVERS", "LOSSES", "Settings", "Observations", "Result", "fit", "one_step_cost", "walking_groups", "EVIDENCE_STEPS", "fit_problem", "restrict"]

HUBER_K, CAUCHY_K = 1.345, 2.3849  # 95 % efficiency at the normal distribution
MEDIAN_CHI6 = 0.94418  # median of sqrt(chi2_6 / 6): per-component RMS of a 6-vector of unit normals


@dataclass(frozen=True, eq=False)
class Result:
    params: np.ndarray
    status: str  # converged | max_iterations | stalled
    iterations: int
    history: dict  # per iteration: iteration, cost, step_norm_m_equivalent, mean_err_pos_mm, mean_err_rot_mrad
    identifiability: identify.Identifiability
    covariance: np.ndarray
    std: np.ndarray  # per parameter; NaN where not identifiable
    sigma_scale: float  # a-posteriori factor on the assumed noise (reduced chi-square, square root)
    pair_weights: dict  # chain -> (N,) robust weights of its pairs
    wall_time_s: float
    solver: str
    cost_initial: float
    cost_final: float
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    extra: dict = field(default_factory=dict)
    prior_std: np.ndarray | None = None  # (P,) the prior's std per parameter (None: truncation)

    def directions(self, nominal, actual=None) -> list[dict]:
        """The combinations the data determine, best first (:func:`poecal.estimation.identify.determined_directions`)."""
        return identify.determined_directions(self.identifiability, self.params, nominal, self.covariance,
                                              self.prior_std, actual)


# ----------------------------------------------------------------------------------------------------------------
# helpers


def robust_weights(u: np.ndarray, loss: str) -> np.ndarray:
    """IRLS weights of pairs whose whitened residual norm is ``u`` noise units.

    >>> robust_weights(np.array([0.5, 2.69]), "huber")
    array([1. , 0.5])
    """
    if loss == "huber":
        return np.where(u <= HUBER_K, 1.0, HUBER_K / np.maximum(u, 1e-300))
    if loss == "cauchy":
        return 1.0 / (1.0 + (u / CAUCHY_K) ** 2)
    return np.ones_like(u)


def _damping_matrix(nominal: np.ndarray, kind: str, scale: np.ndarray) -> np.ndarray:
    """Diagonal D in scaled (metre-equivalent) units."""
    if kind == "identity" or nominal.size % 6:
        return np.ones(nominal.size)
    lengths = np.linalg.norm(nominal.reshape(-1, 6)[:, 3:], axis=1)
    d = 1.0 / np.maximum(np.repeat(lengths, 6), 0.01)  # inversely proportional to link length
    return d / d.mean()


def _subspace_step(lin: Linearisation, scale, B_s, D: np.ndarray, lam: float | None = None):
    """Minimum-norm damped step in the identified subspace: returns dp (parameter units), the predicted
    decrease of the cost, and the damping used (the paper's sigma when ``lam`` is None, else LM's)."""
    AB = (lin.A / scale[None, :]) @ B_s  # (m, k)
    H = AB.T @ AB
    g = AB.T @ lin.z
    if lam is None:  # the paper's sigma = 0.01 lambda_min^+(J^T J)
        ev = np.linalg.eigvalsh(H)
        pos = ev[ev > 0]
        lam = 0.01 * (pos.min() if pos.size else 1e-8)
    Dk = B_s.T @ (D[:, None] * B_s)
    z = -np.linalg.solve(H + lam * Dk, g)
    dp = (B_s @ z) / scale
    predicted = -(g @ z + 0.5 * z @ H @ z)  # decrease of the quadratic model of 0.5 |r|^2
    return dp, predicted, lam


def _row_space(lin: Linearisation, names, settings, noise):
    """The identified directions at the current iterate (orthonormal, scaled units): curvature can make a
    direction that is invisible at the nominal geometry visible near the solution, and the reverse."""
    a = identify.analyse(lin.A, names, settings.max_std, sigma_scale=noise, details=False)
    return a.basis * a.scale[:, None]


class _History:
    """Per-iteration record of a fit: cost, step size and the pairs' mean errors."""

    def __init__(self):
        self.rows: list[tuple] = []

    def add(self, prob: Problem, ws: Workspace, cost: float, step_norm: float, p) -> None:
        pos, rot = prob.errors(p, ws)
        self.rows.append((float(cost), float(step_norm), pos, rot))

    def table(self) -> dict:
        cols = list(zip(*self.rows)) if self.rows else [(), (), (), ()]
        return {"iteration": np.arange(len(self.rows)), "cost": np.array(cols[0], float),
                "step_norm_m_equivalent": np.array(cols[1], float), "mean_err_pos_mm": np.array(cols[2], float),
                "mean_err_rot_mrad": np.array(cols[3], float)}


def _gauss_newton(prob: Problem, ws: Workspace, p0, scale, settings, history: _History, noise, lm=False,
                  full_space: bool = False):
    """Truncated-SVD Gauss-Newton / LM: each step in the identified directions of the current Jacobian, so that
    the iterates reach the exact fit of a curved problem while no unidentified direction receives a step
    (``full_space``: every direction, for a problem whose prior rows make it well posed)."""
    D = _damping_matrix(prob.nominal, settings.damping_matrix, scale)
    names = prob.names
    p = p0.copy()
    lin = prob.linearise(p, ws)
    cost = lin.cost
    status, it = "max_iterations", 0
    lam = None
    if lm:
        As = lin.A / scale[None, :]
        lam = 1e-3 * float(np.max(np.sum(As * As, axis=0)))
    for it in range(1, settings.max_iterations + 1):
        B_s = np.eye(len(names)) if full_space else _row_space(lin, names, settings, noise)
        if B_s.shape[1] == 0:
            status = "converged"
            break
        dp, predicted, _ = _subspace_step(lin, scale, B_s, D, lam)
        step, c_try, accepted = halving_line_search(lambda q: prob.cost(q, ws), p, dp, cost, 30 if not lm else 1)
        p_try = p + step * dp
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
        lin = prob.linearise(p, ws)
        history.add(prob, ws, cost, step_norm, p)
        if rel < settings.tolerance or step_norm < settings.tolerance * (1 + np.linalg.norm(p * scale)):
            status = "converged"
            break
    return p, status, it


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


def _ipopt(prob: Problem, ws: Workspace, p0, B_s, scale, settings: Settings, history: _History,
           grad_ref: float | None = None):
    """IPOPT in the subspace ``p = p0 + B z``: cost and gradient from the numeric problem through a callback,
    the Gauss-Newton Hessian at p0 held constant (the caller re-centres), box bounds as linear constraints."""
    k = B_s.shape[1]
    if k == 0:
        return p0.copy(), "converged", 0, None, grad_ref
    B = B_s / scale[:, None]  # parameter-unit directions
    # IPOPT's tolerances are absolute: scale the cost to a per-residual mean (O(1) at a good fit)
    obj_scale = 1.0 / max(1, 6 * prob.count)
    lin0 = prob.linearise(p0, ws)
    AB = lin0.A @ B
    Hz = obj_scale * (AB.T @ AB)
    last: dict = {}

    def evaluate(z, with_gradient):
        # IPOPT asks for the cost and the gradient at the same point: one evaluation serves both
        if last.get("z") is not None and np.array_equal(last["z"], z) and (last["g"] is not None
                                                                           or not with_gradient):
            return last["f"], last["g"]
        try:
            p = p0 + B @ z
            if with_gradient:
                lin = prob.linearise(p, ws)
                f, g = lin.cost, obj_scale * (B.T @ lin.gradient)
            else:
                f, g = prob.cost(p, ws), None
        except SolveError:  # e.g. anchors that do not settle at a wild trial point: IPOPT backtracks on NaN
            return float("nan"), np.full(k, np.nan)
        last.update(z=z.copy(), f=obj_scale * f, g=g)
        return last["f"], g

    if grad_ref is None:
        grad_ref = float(np.abs(obj_scale * (B.T @ lin0.gradient)).max())
    tol_ref = max(grad_ref, 1e-300)
    z = cs.MX.sym("z", k)
    objective = _Objective(k, evaluate)
    nlp = {"x": z, "f": objective(z)}
    lbg = ubg = None
    if settings.bounds is not None:
        lb, ub = box(prob.names, prob.nominal, settings.bounds)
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
    history.add(prob, ws, prob.cost(p_final, ws), float(np.linalg.norm(B_s @ zs)), p_final)
    return p_final, status, int(stats["iter_count"]), stats["return_status"], grad_ref


def halving_line_search(cost: Callable[[np.ndarray], float], p: np.ndarray, step: np.ndarray, cost_now: float,
                        tries: int = 30) -> tuple[float, float, bool]:
    """``(t, cost(p + t step), accepted)`` for the first of ``t = 1, 1/2, 1/4, ...`` (at most ``tries``) at which
    the cost is finite and does not rise (to rounding); ``accepted`` False when none does.

    >>> halving_line_search(lambda q: float((q[0] - 1.0) ** 2), np.zeros(1), np.array([4.0]), 1.0)
    (0.5, 1.0, True)
    """
    t = 1.0
    for _ in range(tries):
        c = cost(p + t * step)
        if np.isfinite(c) and c <= cost_now * (1 + 1e-15):
            return t, c, True
        t *= 0.5
    return t, c, False


def _ipopt_recentred(prob: Problem, ws: Workspace, p0, basis: Callable[[np.ndarray, int], np.ndarray], scale,
                     settings: Settings, history: _History, g_ref, rounds: int, check_first: bool = True):
    """IPOPT (its Gauss-Newton Hessian constant within a call) re-centred at each solution, in the subspace
    ``basis(p, round)``, until it stops moving or ends unconverged (``check_first=False``: the first call, from a
    clipped start, always re-centres); ``(p, status, iterations, ipopt status)``."""
    p, its, status, ipopt_status = p0, 0, "converged", None
    for k in range(rounds):
        p_new, status, it, ipopt_status, g_ref = _ipopt(prob, ws, p, basis(p, k), scale, settings, history, g_ref)
        its += it
        moved = float(np.linalg.norm((p_new - p) * scale))
        p = p_new
        if (k > 0 or check_first) and (moved < 1e-10 or status != "converged"):
            break
    return p, status, its, ipopt_status


def robust_noise_scale(norms: np.ndarray) -> float:
    """The residuals' noise scale in units of the stated noise, robust to outliers: the median pair's
    per-component RMS over its value for pure noise (:data:`MEDIAN_CHI6`).

    >>> round(robust_noise_scale(np.full(5, 2 * MEDIAN_CHI6)), 12)
    2.0
    """
    return float(np.median(norms) / MEDIAN_CHI6)


def box(names, nominal, bounds) -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) of ``|p - nominal| <= (trans_m, rot_rad)``."""
    trans_m, rot_rad = bounds
    half = np.where(is_rotation(names), rot_rad, trans_m)
    return nominal - half, nominal + half


# ----------------------------------------------------------------------------------------------------------------
# the calibration


def _pooled(norms: dict) -> np.ndarray:
    return np.concatenate(list(norms.values())) if norms else np.zeros(0)


def _noise_scale(prob: Problem, ws: Workspace, p) -> float:
    """A-posteriori factor on the assumed noise std, robust to outliers: the median per-pair RMS whitened
    residual over its value for unit Gaussian noise (equals sqrt of the reduced chi-square for clean data)."""
    u = _pooled(prob.pair_norms(p, ws))
    return float(np.clip(robust_noise_scale(u), 1e-12, 1e12))


def _fit(prob: Problem, ws: Workspace, p, ident, settings: Settings, history: _History, noise: float,
         say) -> tuple:
    """One fit at a fixed noise scale: robust reweighting rounds around the chosen solver."""
    B_s = ident.basis * ident.scale[:, None]  # orthonormal in scaled units
    scale = ident.scale
    status, iterations, ipopt_status = "converged", 0, None
    rounds = settings.irls_iterations if settings.loss != "l2" else 1
    for rnd in range(rounds):
        if settings.loss != "l2":
            norms = prob.pair_norms(p, ws)
            s_hat = robust_noise_scale(_pooled(norms))
            new_w = {k: robust_weights(u / max(s_hat, 1e-300), settings.loss) for k, u in norms.items()}
            if rnd > 0 and max(np.max(np.abs(new_w[k] - prob.robust_w[k])) for k in new_w) < 1e-6:
                break
            prob = prob.with_robust_weights(new_w)
        say(f"{settings.solver}: {'robust round ' + str(rnd + 1) + ', ' if rounds > 1 else ''}"
            f"{prob.obs.total} pairs, {ident.rank} identified directions"
            + (f" (again at the noise the residuals show, {noise:.3g}x the stated)" if noise != 1.0 else ""))
        if settings.solver in ("gn", "lm"):
            p, status, it = _gauss_newton(prob, ws, p, scale, settings, history, noise, lm=settings.solver == "lm")
            iterations += it
        else:  # IPOPT in a fixed subspace; re-centred on the current row space until it stops moving
            def basis(q, k, prob=prob):
                return B_s if k == 0 else _row_space(prob.linearise(q, ws), prob.names, settings, noise)

            p, status, it, ipopt_status = _ipopt_recentred(prob, ws, p, basis, scale, settings, history, None, 5)
            iterations += it
    return p, status, iterations, ipopt_status, prob


def fit(model: Model, obs: Observations, settings: Settings = Settings(),
        progress: Callable[[str], None] | None = None) -> Result:
    """Fit the model's parameters to the observations; returns the calibrated parameters and diagnostics.

    The estimator follows from the settings (:attr:`poecal.options.Settings.estimator`): by default a
    Gaussian prior whose scale the data choose (:func:`_fit_evidence`), a fixed prior, or truncation
    (:func:`_fit_truncated`).
    """
    if obs.total < 2:
        raise InputError(f"only {obs.total} measurement pair(s); a calibration needs many single-support pairs "
                         f"(walk longer, check {option('epsilon_m')} and the support detection)")
    if settings.estimator == "truncate":
        return _fit_truncated(model, obs, settings, progress or (lambda _m: None))
    return _fit_evidence(model, obs, settings, progress or (lambda _m: None))


def one_step_cost(model: Model, obs: Observations, settings: Settings, at: np.ndarray) -> tuple[float, int]:
    """``(cost, rank)``: the cost ``0.5 |r|^2`` after one undamped Gauss-Newton step from ``at`` in the directions
    the observations determine there (truncation at ``settings.max_std``, at the stated noise), and how many.

    For data that a fit at ``at`` nearly solved (the same walk with its joints read a few milliseconds apart)
    this is the calibrated cost without a whole fit: the step is small, so the Gauss-Newton model is exact to
    second order, and ``0.5 |P z|^2`` (``P`` the projection off the determined columns) is its minimum."""
    prob = Problem.build(model, obs, settings.sigma_rot_rad, settings.sigma_trans_m, None, settings.compiled)
    lin = prob.linearise(np.asarray(at, float), prob.workspace())
    ident = identify.analyse(lin.A, prob.names, settings.max_std, details=False)
    AB = (lin.A / ident.scale[None, :]) @ (ident.basis * ident.scale[:, None])
    zeta = np.linalg.lstsq(AB, lin.z, rcond=None)[0]
    return float(lin.cost - 0.5 * float(zeta @ (AB.T @ lin.z))), int(ident.rank)


def _fit_truncated(model: Model, obs: Observations, settings: Settings, say) -> Result:
    """Truncation: each fit in the directions whose std is at most ``max_std``, the others at nominal.

    The noise std of ``settings`` is a starting guess: after each fit the residuals give an a-posteriori
    scale (square root of the reduced chi-square), with which the identified directions are chosen again,
    until the rank and the scale settle. Cleaner data than assumed thus identifies more directions, noisier
    data fewer; the reported std uses the final scale.
    """
    t0 = time.perf_counter()
    prob = Problem.build(model, obs, settings.sigma_rot_rad, settings.sigma_trans_m, settings.prior,
                         settings.compiled)
    ws = prob.workspace()
    names = prob.names
    p = prob.nominal.copy()
    history = _History()
    lin = prob.linearise(p, ws)
    cost0 = lin.cost
    history.add(prob, ws, cost0, 0.0, p)
    noise, last_rank = 1.0, None
    status, iterations, ipopt_status = "converged", 0, None
    for _ in range(settings.noise_rounds if settings.adaptive_noise else 1):
        ident = identify.analyse(lin.A, names, settings.max_std, sigma_scale=noise, details=False)
        if ident.rank == 0:
            measured = "" if last_rank is None else f" at the noise measured in the residuals ({noise:.3g} x assumed)"
            raise SolveError(f"rank 0: the {obs.total} pairs identify no parameter direction to "
                             f"{settings.max_std * 1e3:g} mm{measured}; the motion does not excite the joints or "
                             f"the odometry is too noisy for these pairs (try {option('strategy', 'span')}, a "
                             "longer walk)")
        if ident.rank == last_rank and last_rank is not None:
            break
        p, status, it, ipopt_status, prob = _fit(prob, ws, p, ident, settings, history, noise, say)
        iterations += it
        lin = prob.linearise(p, ws)
        last_rank, noise = ident.rank, _noise_scale(prob, ws, p)  # settled when the new scale keeps the rank
    lin = prob.linearise(p, ws)
    ident_final = identify.analyse(lin.A, names, settings.max_std, sigma_scale=noise)
    sigma_scale = _noise_scale(prob, ws, p) if settings.adaptive_noise else 1.0
    cov = identify.covariance(lin.A, ident_final, sigma_scale)
    std = np.sqrt(np.clip(np.diag(cov), 0, None))
    std = np.where(ident_final.identifiable, std, np.nan)
    if not np.all(np.isfinite(p)):
        raise SolveError("the fit produced non-finite parameters")
    robust = prob.robust_w or {}
    weights = {k: (robust[k].copy() if k in robust else np.ones(v[0].shape[0])) for k, v in obs.pairs.items()}
    return Result(p, status, iterations, history.table(), ident_final, cov, std, sigma_scale, weights,
                  time.perf_counter() - t0, settings.solver, cost0, lin.cost,
                  box(prob.names, prob.nominal, settings.bounds) if settings.bounds else None,
                  {"estimator": "truncate", **({"ipopt_status": ipopt_status} if ipopt_status else {})})


def _fit_evidence(model: Model, obs: Observations, settings: Settings, say) -> Result:
    """The MAP estimate under a Gaussian prior on the deviations from nominal (see :func:`fit_problem`)."""
    prob = Problem.build(model, obs, settings.sigma_rot_rad, settings.sigma_trans_m, None, settings.compiled)
    return fit_problem(prob, settings, say, walking_groups(settings.prior_groups, model.param_names, obs.compliant,
                                                           36 * len(obs.contact_chains)))


def restrict(result: Result, A: np.ndarray, keep: np.ndarray, names) -> Result:
    """``result`` restricted to the parameters at boolean ``keep`` (``names``: theirs), what the data determine of
    them classified with the others' information eliminated from the square-root information ``A`` (at the
    result, without the prior's rows): a tracker's frames, a walk's compliances."""
    keep = np.asarray(keep, bool)
    prior = result.prior_std[keep] if result.prior_std is not None else np.full(int(keep.sum()), np.inf)
    ident = identify.classify(identify.schur_information(A, keep), names, prior, result.sigma_scale)
    bounds = None if result.bounds is None else (result.bounds[0][keep], result.bounds[1][keep])
    return replace(result, params=result.params[keep], covariance=result.covariance[np.ix_(keep, keep)],
                   std=result.std[keep], identifiability=ident,
                   prior_std=None if result.prior_std is None else result.prior_std[keep], bounds=bounds)


def walking_groups(kind: str, param_names, compliant: tuple[str, ...] = (), contact: int = 0
                   ) -> "prior_mod.Groups":
    """The prior's groups of a walking fit: the link parameters' (``kind``, :meth:`Groups.make`), the
    compliances, if any, in a group of their own whose scale the data choose too (rad per N m), and the ``contact``
    parameters of moving soles, if any, in another (sole motion per regressor unit)."""
    groups = prior_mod.Groups.make(kind, param_names)
    index, names, factor = groups.index, groups.names, groups.factor
    for label, n in (("compliance", len(compliant)), ("contact", contact)):
        if n:
            index, names, factor = np.r_[index, np.full(n, len(names))], names + (label,), np.r_[factor, np.ones(n)]
    return groups if len(names) == len(groups.names) else prior_mod.Groups(index, names, factor)


def _prior_groups(groups, names, settings: Settings, fixed_groups: dict):
    """(groups, their starting std, the groups kept fixed): the data-chosen groups as given, or with a fixed
    prior the given translation and rotation std for the chain's parameters; a problem's own fixed groups
    (frames, markers) keep their std either way."""
    if settings.prior is None:
        std = groups.start()
        for g, v in fixed_groups.items():
            std[g] = v
        return groups, std, tuple(fixed_groups)
    comp = prior_mod.Groups.make("component", names)
    index, factor = comp.index.copy(), comp.factor.copy()
    extra = list(fixed_groups)
    for j, g in enumerate(extra):
        index[groups.index == g] = 2 + j
        factor[groups.index == g] = groups.factor[groups.index == g]
    merged = prior_mod.Groups(index, ("translation", "rotation") + tuple(groups.names[g] for g in extra), factor)
    std = np.r_[merged.of(*settings.prior)[:2], [fixed_groups[g] for g in extra]]
    return merged, std, tuple(range(2, 2 + len(extra)))


def _polish_map(mapped: Problem, ws: Workspace, p, settings: Settings, history: _History, count: int):
    """The MAP of ``mapped`` (the problem with the prior's rows) from ``p`` by Levenberg-Marquardt or by IPOPT
    under the bounds: ``(p, status, iterations, ipopt status)``."""
    names, nom = mapped.names, mapped.nominal
    scale = identify.parameter_scale(names)
    if settings.solver == "lm":
        p, status, it = _gauss_newton(mapped, ws, p, scale, settings, history, 1.0, lm=True, full_space=True)
        return p, status, it, None
    start = np.clip(p, *box(names, nom, settings.bounds)) if settings.bounds else p
    # IPOPT's tolerance against the gradient at nominal (at the MAP start it is ~0)
    g_ref = float(np.abs(mapped.linearise(nom, mapped.workspace()).gradient).max()) / max(1, 6 * count)
    # from the box's start, then re-centring the constant Gauss-Newton Hessian at the solution
    return _ipopt_recentred(mapped, ws, start, lambda q, k: np.diag(scale), scale, settings, history, g_ref, 5,
                            check_first=False)


def _nothing_determined(prob, ws: Workspace, p, s: float) -> SolveError:
    """The error of a fit whose data determine no direction better than the prior, with the likelier cause."""
    median = _noise_scale(prob, ws, p)
    tails = (f"; the residuals are heavy-tailed (their RMS is {s:.3g}x the stated noise, their median "
             f"{median:.3g}x): outliers? use {option('loss', 'huber')}") if s > 2 * median else ""
    return SolveError(f"rank 0: the {prob.count} {prob.unit} determine no parameter direction better than the prior; "
                      f"the motion does not excite the joints or the odometry is too noisy for these pairs "
                      f"(try {option('strategy', 'span')}, a longer walk){tails}")


def _evidence_record(settings: Settings, groups, std, post, ipopt_status) -> dict:
    """What a MAP fit records of its prior: the estimator, the groups' std, their grouping, the evidence."""
    extra = {"estimator": settings.estimator, "prior_std": dict(zip(groups.names, map(float, std))),
             # the grouping the fit used: a fixed prior's is translation / rotation, whatever settings.prior_groups says
             "prior_groups": "component" if settings.prior is not None else settings.prior_groups,
             "log_evidence": post.log_evidence,
             "effective_parameters": dict(zip(groups.names, map(float, post.effective)))}
    if ipopt_status:
        extra["ipopt_status"] = ipopt_status
    return extra


#: Fixed-point steps of the prior's scales per linearisation: the iterations re-linearise and continue the fixed
#: point, so converging it at every intermediate point is wasted work (with several prior groups each step is an
#: SVD); the fits stop only once the scales have settled (measured: the same iterations and results to 1e-8).
EVIDENCE_STEPS = 3


def fit_problem(prob, settings: Settings, say, groups: "prior_mod.Groups", fixed_groups: dict | None = None,
                start: np.ndarray | None = None, start_std: np.ndarray | None = None) -> Result:
    """The MAP estimate of any problem (walking pairs, a tracker's measurements) under a Gaussian prior on the
    deviations from nominal, its scale chosen by the data (maximum evidence, :mod:`poecal.estimation.prior`) unless
    ``settings.prior`` fixes it, the noise scale estimated along. ``fixed_groups`` (group index -> std) keeps
    some groups' std as given (a tracker frame or marker offsets: a prior so wide it is flat).

    Each iteration linearises at the current estimate, maximises the evidence of that linear model over the
    prior std and the noise scale, and steps to the posterior mean (a Gauss-Newton step on the MAP objective
    ``0.5 (|r_w|^2 + s^2 |d / tau|^2)``, halved while it would raise it), until step and scales settle.
    ``lm`` then polishes the MAP with Levenberg-Marquardt, ``ipopt`` solves it under the bounds; the scales
    stay as chosen. ``start`` (parameters) and ``start_std`` (per group; NaN: the default) warm-start it.
    """
    t0 = time.perf_counter()
    names, nom = prob.names, prob.nominal
    fit_std = settings.prior is None
    groups, std, fixed = _prior_groups(groups, names, settings, fixed_groups or {})
    if start_std is not None and fit_std:
        std = np.where(np.isfinite(start_std) & ~np.isin(np.arange(std.size), fixed), start_std, std)
    s = 1.0
    ws = prob.workspace()
    p = nom.copy() if start is None else np.asarray(start, float).copy()
    history = _History()
    lin = prob.linearise(p, ws)
    cost0 = lin.cost
    history.add(prob, ws, cost0, 0.0, p)
    robust = settings.loss != "l2"
    scale_m = identify.parameter_scale(names)
    status, it = "max_iterations", 0
    say(f"{settings.solver}: {prob.count} {prob.unit}, {len(names)} parameters, "
        f"{'the prior scale chosen by the data' if fit_std else 'a fixed prior'}")
    post = None
    for it in range(1, settings.max_iterations + 1):
        if robust:  # reweight (IRLS) at the current fit and a robust noise scale (the median pair), which then
            # stands for the noise: outliers would inflate a sum of squares, even down-weighted
            norms = prob.pair_norms(p, ws)
            s = float(np.clip(robust_noise_scale(_pooled(norms)), prior_mod.NOISE_FLOOR, 1e12)) \
                if settings.adaptive_noise else s
            prob = prob.with_robust_weights({k: robust_weights(u / s, settings.loss) for k, u in norms.items()})
            lin = prob.linearise(p, ws)
        d = p - nom
        post = prior_mod.posterior(lin.A, lin.A @ d - lin.z, lin.rho2, lin.rows - lin.anchors, groups, std, s,
                                   fit_std=fit_std, fit_noise=settings.adaptive_noise and not robust,
                                   fixed=tuple(fixed), max_iterations=EVIDENCE_STEPS)
        moved = np.max(np.abs(np.log(post.std) - np.log(std))) if fit_std else 0.0
        moved = max(moved, abs(np.log(post.noise_scale) - np.log(s)))
        std, s = post.std, post.noise_scale
        tau = groups.expand(std)

        def map_cost(q, c=None):
            return (prob.cost(q, ws) if c is None else c) + 0.5 * s * s * float(np.sum(((q - nom) / tau) ** 2))

        c_now = map_cost(p, lin.cost)
        step = post.mean - d
        t, c_try, accepted = halving_line_search(map_cost, p, step, c_now)
        if not accepted:
            if not np.isfinite(c_try):
                raise SolveError("the fit diverged: the residuals became non-finite")
            # at the floor of rounding the quadratic model predicts no real decrease either: converged
            q0 = float(np.sum((lin.A @ np.zeros_like(d) + lin.z) ** 2)) + s * s * float(np.sum((d / tau) ** 2))
            q1 = float(np.sum((lin.A @ step + lin.z) ** 2)) + s * s * float(np.sum(((d + step) / tau) ** 2))
            status = "converged" if 0.5 * (q0 - q1) <= 1e3 * np.finfo(float).eps * max(c_now, 1.0) else "stalled"
            break
        p = p + t * step
        lin = prob.linearise(p, ws)
        sd = np.sqrt(np.clip(np.diag(post.covariance), 1e-300, None))
        size = float(np.max(np.abs(t * step) / sd))
        step_m = float(np.linalg.norm(t * step * scale_m))
        history.add(prob, ws, lin.cost, step_m, p)
        # converged: the step is far below the posterior std and the scales have settled, or the step is at the
        # rounding floor (a noise-free fit, whose noise scale then only wanders far below the stated noise)
        if (size < 1e-6 and moved < 1e-6) or step_m < settings.tolerance * (1 + float(np.linalg.norm(p * scale_m))):
            status = "converged"
            break
    # the posterior at the estimate, with the scales as chosen
    post = prior_mod.posterior(lin.A, lin.A @ (p - nom) - lin.z, lin.rho2, lin.rows - lin.anchors, groups, std, s,
                               fit_std=False, fit_noise=False)
    tau = groups.expand(std)
    ipopt_status = None
    iterations = it
    if settings.solver != "gn":  # polish the MAP with the chosen solver, the scales fixed
        p, status, extra_it, ipopt_status = _polish_map(prob.with_prior(tau / s), ws, p, settings, history,
                                                        prob.count)
        iterations += extra_it
        lin = prob.linearise(p, ws)
        post = prior_mod.posterior(lin.A, lin.A @ (p - nom) - lin.z, lin.rho2, lin.rows - lin.anchors, groups, std,
                                   s, fit_std=False, fit_noise=False)
    if not np.all(np.isfinite(p)):
        raise SolveError("the fit produced non-finite parameters")
    ident = identify.classify(lin.A, names, tau, s)
    if ident.rank == 0:
        raise _nothing_determined(prob, ws, p, s)
    weights = prob.robust_weights_by_chain()
    cov = post.covariance
    extra = _evidence_record(settings, groups, std, post, ipopt_status)
    return Result(p, status, iterations, history.table(), ident, cov, np.sqrt(np.clip(np.diag(cov), 0, None)), s,
                  weights, time.perf_counter() - t0, settings.solver, cost0, lin.cost,
                  box(names, nom, settings.bounds) if settings.bounds else None, extra, tau)
