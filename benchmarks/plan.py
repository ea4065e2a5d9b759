"""Cost of ``poecal plan``'s excitation constraints: their Jacobian by the chain rule of the samples'
Jacobians (:func:`poecal.planning.constraints.phase_constraints`, the default) against CasADi's own AD of the same constraints
(``chain_rule=False``) in the same run: per Jacobian evaluation of one phase, and for a whole plan. Then the
objective: one phase's A-optimal criterion and its gradient as the planner builds it (the pairs' whitened
Jacobians side by side, one product, LAPACK's LU: :func:`poecal.estimation.design.symbolic_information`,
:func:`~poecal.estimation.design.a_optimal`) against the earlier form (each pair's ``J^T J`` summed, an MX
inverse), the same values.

Run by hand: ``python benchmarks/plan.py [--robot dyros_jet] [--duration 15]``. Prints a table; asserts nothing.
The whole plan is timed once each way; the predicted errors printed show that both plans are the same.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as cs  # noqa: E402
import numpy as np  # noqa: E402

from poecal import datasets  # noqa: E402
from poecal.geometry.robot import Robot  # noqa: E402
from poecal.planning import constraints
from poecal.planning import options
from poecal.planning import postures
from poecal.planning import schedule


def best_of(f, repeat: int = 20) -> float:
    f()
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        times.append(time.perf_counter() - t0)
    return min(times)


def objective_costs(robot: Robot, opts: options.PlanOptions) -> list[tuple[str, float, float, float]]:
    """(label, criterion ms, gradient ms, value) of one left-support phase's objective, each form."""
    from poecal.estimation import design

    chain = robot.model.chains["left"]
    n = max(2, int(round(opts.excite_s * opts.design_rate_hz)))
    rng = np.random.default_rng(2)
    lim = robot.limits(chain.joint_names)
    lim = np.where(np.isfinite(lim), lim, [-1.0, 1.0])
    Qn = rng.uniform(lim[:, 0], lim[:, 1], (1, chain.n_joints)) + np.cumsum(
        rng.normal(0.0, 0.02, (n + 1, chain.n_joints)), axis=0)
    w = np.r_[np.full(3, 1 / opts.noise[0]), np.full(3, 1 / opts.noise[1])]
    P = chain.n_params
    A = rng.normal(size=(P, P))
    A = A @ A.T
    X0 = cs.DM(np.diag(np.full(P, 1 / 0.005**2)))
    Q = cs.MX.sym("Q", n + 1, chain.n_joints)
    info = design.pair_information_function(chain, tuple(float(x) for x in w))
    F_pairs = info.map("sum_pairs", "serial", n, [], [0])(Q[:-1, :].T, Q[1:, :].T)
    forms = [("each pair's J^T J, MX inverse", cs.trace(cs.mtimes(cs.DM(A), cs.inv(X0 + F_pairs)))),
             ("Jacobians side by side, LAPACK LU", design.a_optimal(A, X0 + design.symbolic_information(chain, Q, w)))]
    out = []
    for label, expr in forms:
        f = cs.Function("f", [Q], [expr])
        g = cs.Function("g", [Q], [cs.gradient(expr, Q)])
        out.append((label, best_of(lambda: f(Qn)) * 1e3, best_of(lambda: g(Qn)) * 1e3, float(f(Qn))))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", default="dyros_jet")
    ap.add_argument("--duration", type=float, default=15.0, help="the whole plan's duration (s)")
    ap.add_argument("--excite", type=float, default=6.45, help="one phase's duration (s), for the Jacobian")
    args = ap.parse_args(argv)
    robot = Robot.load(datasets.robot_spec(args.robot))
    opts = options.PlanOptions(excite_s=args.excite)
    st = postures.stance_postures(robot, opts)[0]["left"]
    cons = constraints.constraint_functions(robot, "left", opts)
    target = postures.posture_pool(robot, st, opts, cons, np.random.default_rng(0), 1)[0]
    x = np.random.default_rng(1).normal(0.0, 0.05, opts.bases * len(constraints.phase_variables(robot, "left")))
    xs = cs.MX.sym("x", x.size)
    rows = []
    for label, chain_rule in (("CasADi AD", False), ("chain rule", True)):
        g = constraints.phase_constraints(robot, "left", opts, cons, st.up, target, chain_rule=chain_rule)[0]
        jac = cs.Function("phase_jacobian", [xs], [cs.jacobian(g(xs), xs)])
        rows.append((label, best_of(lambda: jac(x)) * 1e3, g.size1_out(0)))
    print(f"{args.robot}: the Jacobian of one {args.excite:g} s phase's constraints ({rows[0][2]} rows, {x.size} "
          "coefficients), best of 20")
    for label, ms, _ in rows:
        print(f"  {label:12s} {ms:8.2f} ms   {rows[0][1] / ms:5.1f}x")
    objective_rows = objective_costs(robot, opts)
    print(f"{args.robot}: one {args.excite:g} s phase's criterion and its gradient at the design rate, best of 20")
    for label, f_ms, g_ms, value in objective_rows:
        print(f"  {label:34s} f {f_ms:6.2f} ms  gradient {g_ms:6.2f} ms  {objective_rows[0][2] / g_ms:5.1f}x   "
              f"{value:.10g}")
    real = constraints.phase_constraints
    plans = []
    for label, chain_rule in (("CasADi AD", False), ("chain rule", True)):
        constraints.phase_constraints = lambda *a, _c=chain_rule, **k: real(*a, **{**k, "chain_rule": _c})
        t0 = time.perf_counter()
        p = schedule.plan(robot, options.PlanOptions(duration_s=args.duration))
        plans.append((label, time.perf_counter() - t0, p.history.random_rms_mm[-1]))
    constraints.phase_constraints = real
    print(f"{args.robot}: a whole {args.duration:g} s plan (predicted random-configuration error)")
    for label, s, mm in plans:
        print(f"  {label:12s} {s:8.1f} s    {plans[0][1] / s:5.1f}x   {mm:.3f} mm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
