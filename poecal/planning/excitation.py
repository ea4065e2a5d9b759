"""Excitation phases: the Fourier terms IPOPT adds to a minimum-jerk move so that the phase's pairs lower the
design criterion most (:class:`poecal.estimation.design.Design`), and the destination of each phase.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as cs
import numpy as np

from .. import simulate as sim_mod
from ..errors import SolveError
from ..estimation import design, evaluate
from ..estimation.design import Design
from ..geometry.robot import Robot
from ..walking.motion import minimum_jerk_move
from .constraints import Constraints, phase_constraints, phase_variables
from .options import PlanOptions
from .postures import Stance, feasible_move
from .trajectory import basis, linear_excess, move_duration, sample_times, speed_bounds

__all__ = ['IPOPT_OPTIONS', 'FEASIBLE_TOL', 'ExciteReport', 'BestFeasible', 'walk_sensitivity', 'seen_by', 'excite',
           'next_posture', 'add_segment']


@dataclass(frozen=True, eq=False)
class ExciteReport:
    """How an excitation phase was found: its support side, IPOPT's status and iterations, the coefficients
    (``vec(C)``), the margins its linear constraints kept (``fine``, or ``wide`` after a bound broke between
    samples) and the refinement pass that replaced it (0: the sequential design's)."""

    side: str
    ipopt: str
    iterations: int
    coefficients: np.ndarray
    margins: str
    refined: int = 0

    def to_json(self) -> dict:
        out = {"side": self.side, "ipopt": self.ipopt, "iterations": self.iterations, "margins": self.margins}
        return {**out, "refined": self.refined} if self.refined else out


#: IPOPT's options for an excitation phase (its iteration cap added): a quasi-Newton Hessian (the criterion's
#: exact one costs more than the iterations it saves), its update inside the factorised system rather than by
#: Sherman-Morrison (a dozen more solves an iteration), and MUMPS's workspace 100 % above its estimate rather
#: than 1000 % (memory cleared at every factorisation): the same iterates, a 6.4 s TALOS phase 17 -> 8 s.
IPOPT_OPTIONS = {"ipopt.hessian_approximation": "limited-memory", "ipopt.limited_memory_aug_solver": "extended",
                 "ipopt.mumps_mem_percent": 100, "ipopt.print_level": 0, "print_time": 0, "ipopt.tol": 1e-6,
                 "ipopt.acceptable_tol": 1e-4, "ipopt.sb": "yes"}


#: The largest constraint violation of a phase IPOPT's result (or one of its iterates) may have and be kept.
FEASIBLE_TOL = 1e-6


class BestFeasible(cs.Callback):
    """IPOPT's iteration callback that keeps the iterate of lowest objective among those that keep every
    constraint within :data:`FEASIBLE_TOL`. A phase at its iteration cap can end on an iterate that breaks a
    constraint while iterates before it kept them all (a TALOS draft phase: 38 of its 51); :func:`excite` keeps the
    best of those rather than solving the phase again from a random start with the full cap. TALOS's 60 s plan,
    seeds 0-3 alone: 182-280 s -> 144-155 s, the predicted random-configuration error 1.420 against 1.433 mm."""

    def __init__(self, nx: int, lbg: np.ndarray, ubg: np.ndarray):
        cs.Callback.__init__(self)
        self.nx, self.ng = nx, lbg.size
        # the violation is measured in CasADi: converting a DM of thousands of rows to numpy costs milliseconds
        self.lbg, self.ubg = cs.DM(lbg), cs.DM(ubg)
        self.best: tuple[float, np.ndarray] | None = None  # (objective, coefficients)
        self.construct("plan_excite_best_feasible", {})

    def get_n_in(self):
        return cs.nlpsol_n_out()

    def get_n_out(self):
        return 1

    def get_name_in(self, i):
        return cs.nlpsol_out(i)

    def get_name_out(self, i):
        return "ret"

    def get_sparsity_in(self, i):
        size = {"x": self.nx, "lam_x": self.nx, "f": 1, "g": self.ng, "lam_g": self.ng}.get(cs.nlpsol_out(i), 0)
        return cs.Sparsity.dense(size) if size else cs.Sparsity(0, 0)

    def eval(self, arg):
        f, g = float(arg[1]), arg[2]
        viol = float(cs.mmax(cs.fmax(cs.fmax(self.lbg - g, g - self.ubg), 0.0)))
        if viol <= FEASIBLE_TOL and (self.best is None or f < self.best[0]):
            self.best = (f, np.array(arg[0].nonzeros()))
        return [0]


def walk_sensitivity(robot: Robot, seed: int = 0, n: int = 300) -> np.ndarray:
    """The sensitivity (:func:`poecal.estimation.design.sensitivity`) of a nominal 15 s circle walk's frame pairs within
    its single-support phases (``n`` per foot): what the held-out walk error measures."""
    sim = sim_mod.simulate(robot, sim_mod.Gait(), sim_mod.Noise(), seed=seed + 1, actual=robot.model.nominal)
    rng = np.random.default_rng(seed)
    pairs = {}
    for foot, chain in robot.model.chains.items():
        idx = evaluate.within_phase_pairs(sim.stance, sim.camera_time_s, foot)
        idx = idx[rng.choice(len(idx), min(n, len(idx)), replace=False)]
        q = sim.truth_q[:, [robot.joint_names.index(j) for j in chain.joint_names]]
        pairs[foot] = (q[idx[:, 0]], q[idx[:, 1]])
    return design.sensitivity(robot.model, pairs)


def seen_by(chain, limits: np.ndarray, w, n: int = 40, seed: int = 0) -> np.ndarray:
    """(P,) True for the parameters the relative poses of ``chain`` depend on (in ``n`` random pairs of
    configurations within ``limits``, unbounded joints +-pi; ``w`` the whitening, 1/std, of the design)."""
    rng = np.random.default_rng(seed)
    lim = np.where(np.isfinite(limits), limits, [-np.pi, np.pi])
    qa, qb = (rng.uniform(lim[:, 0], lim[:, 1], (n, chain.n_joints)) for _ in range(2))
    d = np.diag(design.information(chain, qa, qb, w))
    return d > 1e-12 * d.max()  # (the first link's parameters cancel to rounding)


def excite(robot: Robot, stance: Stance, dsg: Design, options: PlanOptions, rng: np.random.Generator,
           constraints: Constraints, q_from: np.ndarray | None = None, q_to: np.ndarray | None = None,
           start: np.ndarray | None = None, wide: bool = False, max_iterations: int | None = None
           ) -> tuple[np.ndarray, dict]:
    """The excite phase from ``q_from`` to ``q_to`` (both at rest; default ``stance.up``): the minimum-jerk move
    between them plus the Fourier terms IPOPT chooses (from ``start``, an earlier phase's ``coefficients``, if
    given); its joint trajectory at ``rate_hz`` and IPOPT's report, with the ``coefficients`` (an array) and the
    ``margins`` its linear constraints kept (``fine``; ``wide`` when the fine ones broke a bound between samples,
    :func:`phase_constraints`). ``max_iterations``: IPOPT's cap for the first start (the options' for the
    others, and by default)."""
    q_from = stance.up if q_from is None else q_from
    q_to = stance.up if q_to is None else q_to
    names = robot.joint_names
    side = stance.side
    var = phase_variables(robot, side)
    iv = [names.index(j) for j in var]
    K, nv, T = options.bases, len(var), options.excite_s
    C = cs.MX.sym("C", K, nv)
    # objective: the information of the camera-rate pairs of this phase added to what came before
    # the objective's pairs at the design rate: for increment noise a pair's information grows with the square
    # of its step, so the camera-rate information is that of the design-rate pairs times design/camera rate
    rate = min(options.design_rate_hz, options.camera_rate_hz)
    n_cam = max(2, int(round(T * rate)))
    s_cam = np.linspace(0.0, 1.0, n_cam + 1)
    base = minimum_jerk_move(q_from, q_to, T, s_cam * T)[0]
    Q = cs.MX(cs.DM(base))
    Qv = cs.DM(base[:, iv]) + cs.DM(basis(s_cam, K)) @ C
    for k, col in enumerate(iv):
        Q[:, col] = Qv[:, k]
    chain = robot.model.chains[side]
    ic = [names.index(j) for j in chain.joint_names]
    F_phase = design.symbolic_information(chain, Q[:, ic], dsg.w) * (rate / options.camera_rate_hz)
    now = dsg.criterion()
    # what no motion of this chain can lower (the other leg's parameters): the criterion with every parameter
    # the chain sees known; the objective runs from 1 (now) to 0 (that floor), so that a phase on one foot is
    # not judged by the other leg's error, which would leave IPOPT a nearly flat objective
    floor = dsg.criterion(np.diag(1e8 * seen_by(chain, robot.limits(chain.joint_names), dsg.w) / dsg.prior_var))
    objective = (dsg.criterion(F_phase) - floor) / max(now - floor, 1e-12 * now)
    g_fun, lbg, ubg = phase_constraints(robot, side, options, constraints, q_from, q_to, wide)
    x = cs.vec(C)
    solvers: dict[int, cs.Function] = {}
    tracker = BestFeasible(K * nv, lbg, ubg)

    def solver_for(cap: int) -> cs.Function:
        if cap not in solvers:
            solvers[cap] = cs.nlpsol(
                "plan_excite", "ipopt", {"x": x, "f": objective, "g": g_fun(x)},
                {**IPOPT_OPTIONS, "ipopt.max_iter": cap, "iteration_callback": tracker})
        return solvers[cap]

    best = None
    for attempt in range(3):
        # a start that found no feasible point within a lower cap is followed by starts with the full one
        solver = solver_for(max_iterations if attempt == 0 and max_iterations else options.max_iterations)
        # a seeded start away from the static posture (where the gradient vanishes); a moving base path starts
        # from its own (checked) path first
        moving = not np.array_equal(q_from, q_to)
        if attempt == 0 and start is not None:
            x0 = np.asarray(start, float)
        else:
            x0 = np.zeros(K * nv) if attempt == 0 and moving else rng.normal(0.0, 0.05 / (attempt + 1), K * nv)
        tracker.best = None
        sol = solver(x0=x0, lbg=lbg, ubg=ubg)
        stats = solver.stats()
        gval = np.asarray(sol["g"]).ravel()
        viol = float(np.max(np.r_[lbg - gval, gval - ubg, 0.0]))
        if viol <= FEASIBLE_TOL and (best is None or float(sol["f"]) < best[1]):
            best = (np.asarray(sol["x"]).ravel(), float(sol["f"]), stats["return_status"], int(stats["iter_count"]))
        elif tracker.best is not None and (best is None or tracker.best[0] < best[1]):
            best = (tracker.best[1], tracker.best[0], f"{stats['return_status']} (its best feasible iterate kept)",
                    int(stats["iter_count"]))
        if best is not None:  # a feasible phase: another start costs as much again for little (measured)
            break
    if best is None and moving:
        # IPOPT can leave even a feasible start; the move alone (no Fourier terms) is a phase that keeps the bounds
        gval = np.asarray(g_fun(np.zeros(K * nv))).ravel()
        if np.all(gval >= lbg - 1e-9) and np.all(gval <= ubg + 1e-9):
            best = (np.zeros(K * nv), 1.0, "the move alone (IPOPT found no feasible excitation)", 0)
    if best is None:
        raise SolveError(f"no feasible excitation for the {side} support: the constraints (joint limits with "
                         f"{options.limit_margin_rad} rad margin, centre of mass over the sole, swing clearance, "
                         f"speed limits, joint torques within {options.effort_share:g} of the URDF's <limit effort>, "
                         "in N m) leave no motion; relax them (a larger sole, a smaller margin, --effort-share)")
    coef = best[0].reshape(nv, K).T  # vec is column-major
    t = sample_times(T, options.rate_hz)
    q = minimum_jerk_move(q_from, q_to, T, t)[0]
    q[:, iv] += basis(t / T, K) @ coef
    if not wide and linear_excess(robot, q, options) > 0:
        return excite(robot, stance, dsg, options, rng, constraints, q_from, q_to, start, wide=True,
                      max_iterations=max_iterations)
    return q, ExciteReport(side, best[2], best[3], best[0], "wide" if wide else "fine")


def next_posture(robot: Robot, stance: Stance, dsg: Design, options: PlanOptions, rng: np.random.Generator,
                 constraints, here: np.ndarray, pool: np.ndarray) -> np.ndarray:
    """Where the next excitation phase on ``stance.side`` travels from ``here``: of ``candidates`` random
    postures of ``pool``, the one whose minimum-jerk move in ``excite_s`` (at most 70 % of the speed bounds:
    the excitation needs the rest) keeps every constraint at every sample, leaves a feasible way back to
    ``stance.up``, and lowers the design criterion (:class:`Design`) most by itself; ``stance.up`` if none does."""
    names = robot.joint_names
    chain = robot.model.chains[stance.side]
    ic = [names.index(j) for j in chain.joint_names]
    step = max(1, int(round(options.rate_hz / options.camera_rate_hz)))
    T = options.excite_s
    bounds = speed_bounds(robot, names, options)
    best = (np.inf, stance.up)
    for k in rng.choice(pool.shape[0], min(options.candidates, pool.shape[0]), replace=False):
        target = pool[k]
        if (move_duration(target - here, options, bounds) > 0.7 * T
                or move_duration(stance.up - target, options, bounds) > 0.7 * T):
            continue
        move = feasible_move(here, target, T, options, constraints)
        if move is None or feasible_move(target, stance.up, T, options, constraints) is None:
            continue
        qc = np.vstack([move, target])[::step][:, ic]
        f = dsg.criterion(design.information(chain, qc[:-1], qc[1:], dsg.w))
        if f < best[0]:
            best = (f, target)
    return best[1]


def add_segment(dsg: Design, robot: Robot, q: np.ndarray, side: str, options: PlanOptions) -> None:
    """The information of a single-support segment on ``side`` (full joint vectors at ``rate_hz``) added to the
    design, sampled at the camera's rate."""
    chain = robot.model.chains[side]
    step = max(1, int(round(options.rate_hz / options.camera_rate_hz)))
    dsg.add(chain, q[::step][:, [robot.joint_names.index(j) for j in chain.joint_names]])
