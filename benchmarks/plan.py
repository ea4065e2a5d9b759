"""Cost of ``poecal plan`` against the planner before its compiled kernels, in the same run.

1. One phase's constraint Jacobian: CasADi's own AD of the constraints (``chain_rule=False``) on its virtual
   machine, the chain rule of the samples' Jacobians (:func:`poecal.planning.constraints.phase_constraints`) on
   the virtual machine, and the same with the constraints compiled (the default).
2. One phase's A-optimal criterion and its gradient (:func:`poecal.estimation.design.symbolic_information`,
   :func:`~poecal.estimation.design.a_optimal`), the whitened Jacobians on the virtual machine and compiled.
3. A whole plan, each in a fresh process: the earlier planner (every function on CasADi's virtual machine,
   ``POECAL_NO_COMPILE=1``, and IPOPT's quasi-Newton update by Sherman-Morrison with MUMPS's default workspace)
   against the current one (compiled kernels, loaded from the cache: they are compiled once per robot, and
   :data:`poecal.planning.excitation.IPOPT_OPTIONS`), with the predicted random-configuration error of both
   (the plan's quality).
4. ``--sides``: instead, the current planner three ways, each in a fresh process timed whole: both support sides
   in this one process with glibc's own allocator settings (``--workers 1``, :func:`poecal.memory.keep_heap_top`
   not called), the same with the heap's top kept, and the default (the two sides on two processes, the heap's
   top kept); the plan is the same all three ways, the predicted error printed to show it.
5. ``--cold``: instead, the current planner's first run for a robot (an empty kernel cache: every kernel compiled,
   in the background from the plan's start, :func:`poecal.planning.schedule.build_kernels_ahead`) against its
   second (the same cache, now full), ``--repeat`` times in turn, each in a fresh process timed whole.

Run by hand: ``python benchmarks/plan.py [--robot talos] [--duration 60] [--sides | --cold [--repeat 2]]``. Prints a table;
asserts nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
os.environ.setdefault("OMP_NUM_THREADS", "1")

import casadi as cs  # noqa: E402
import numpy as np  # noqa: E402

from poecal import datasets  # noqa: E402
from poecal.geometry.robot import Robot  # noqa: E402
from poecal.planning import constraints
from poecal.planning import options
from poecal.planning import postures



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
    from poecal.estimation import design, residual

    chain = robot.model.chains["left"]
    n = max(2, int(round(opts.excite_s * opts.design_rate_hz)))
    rng = np.random.default_rng(2)
    lim = robot.limits(chain.joint_names)
    lim = np.where(np.isfinite(lim), lim, [-1.0, 1.0])
    Qn = rng.uniform(lim[:, 0], lim[:, 1], (1, chain.n_joints)) + np.cumsum(
        rng.normal(0.0, 0.02, (n + 1, chain.n_joints)), axis=0)
    w = residual.weights(*opts.noise)
    P = chain.n_params
    A = rng.normal(size=(P, P))
    A = A @ A.T
    X0 = cs.DM(np.diag(np.full(P, 1 / 0.005**2)))
    Q = cs.MX.sym("Q", n + 1, chain.n_joints)
    symbolic = design.pair_jacobian_transposed(chain, tuple(float(x) for x in w))
    Jt_vm = symbolic.map("vm_jacobians", "serial", n, [], [])(Q[:-1, :].T, Q[1:, :].T)
    forms = [("whitened Jacobians on the VM", design.a_optimal(A, X0 + cs.mtimes(Jt_vm, Jt_vm.T))),
             ("compiled whitened Jacobians", design.a_optimal(A, X0 + design.symbolic_information(chain, Q, w)))]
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
    ap.add_argument("--cold", action="store_true", help="the first plan (empty kernel cache) against the second")
    ap.add_argument("--repeat", type=int, default=1, help="with --cold: pairs of runs")
    ap.add_argument("--sides", action="store_true", help="one process (glibc's heap, then kept) against two")
    ap.add_argument("--one", choices=["earlier", "current", "one-process-glibc", "one-process"],
                    help=argparse.SUPPRESS)  # a whole plan, this process
    ap.add_argument("--out", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.one:
        return one_plan(args)
    if args.cold:
        return cold_and_warm(args)
    if args.sides:
        return one_or_two_processes(args)
    robot = Robot.load(datasets.robot_spec(args.robot))
    opts = options.PlanOptions(excite_s=args.excite)
    st = postures.stance_postures(robot, opts)[0]["left"]
    cons = constraints.constraint_functions(robot, "left", opts)
    target = postures.posture_pool(robot, st, opts, cons, np.random.default_rng(0), 1)[0]
    x = np.random.default_rng(1).normal(0.0, 0.05, opts.bases * len(constraints.phase_variables(robot, "left")))
    xs = cs.MX.sym("x", x.size)
    rows = []
    symbolic = constraints.constraint_functions(robot, "left", opts, compile=False)
    for label, chain_rule, c in (("CasADi AD, VM", False, symbolic), ("chain rule, VM", True, symbolic),
                                 ("chain rule, compiled", True, cons)):
        g = constraints.phase_constraints(robot, "left", opts, c, st.up, target, chain_rule=chain_rule)[0]
        jac = cs.Function("phase_jacobian", [xs], [cs.jacobian(g(xs), xs)])
        rows.append((label, best_of(lambda: jac(x)) * 1e3, g.size1_out(0)))
    print(f"{args.robot}: the Jacobian of one {args.excite:g} s phase's constraints ({rows[0][2]} rows, {x.size} "
          "coefficients), best of 20")
    for label, ms, _ in rows:
        print(f"  {label:22s} {ms:8.2f} ms   {rows[0][1] / ms:5.1f}x")
    objective_rows = objective_costs(robot, opts)
    print(f"{args.robot}: one {args.excite:g} s phase's criterion and its gradient at the design rate, best of 20")
    for label, f_ms, g_ms, value in objective_rows:
        print(f"  {label:34s} f {f_ms:6.2f} ms  gradient {g_ms:6.2f} ms  {objective_rows[0][2] / g_ms:5.1f}x   "
              f"{value:.10g}")
    print(f"{args.robot}: a whole {args.duration:g} s plan, each in a fresh process (plan time; the criterion; "
          "the predicted random-configuration error of motion.csv)")
    plans = []
    for which in ("earlier", "current"):
        with tempfile.TemporaryDirectory() as tmp:
            env = {**os.environ, **({"POECAL_NO_COMPILE": "1"} if which == "earlier" else {})}
            r = subprocess.run([sys.executable, __file__, "--one", which, "--robot", args.robot, "--duration",
                                str(args.duration), "--out", tmp + "/plan"], env=env, capture_output=True, text=True)
            if r.returncode:
                sys.exit(f"the {which} planner failed: {r.stderr.strip().splitlines()[-1:]}")
            d = json.loads(Path(tmp, "plan", "plan.json").read_text())
        plans.append((which, d["plan_time_s"], d["history"]["random_rms_mm"][-1], d["predicted"]["plan"]["random_rms_mm"]))
    for which, s, running, mm in plans:
        print(f"  {which:8s} {s:8.1f} s   {plans[0][1] / s:5.1f}x   running estimate {running:.3f} mm, "
              f"predicted {mm:.3f} mm ({mm / plans[0][3]:.3f}x the earlier)")
    return 0


def cold_and_warm(args) -> int:
    """The current planner with an empty kernel cache, then with the one it filled, ``args.repeat`` times."""
    print(f"{args.robot}: a whole {args.duration:g} s plan, the first (empty kernel cache) and the second run, each "
          "a fresh process (whole process; the planner's own time; the predicted random-configuration error)")
    for rep in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            cache = Path(tmp, "cache")
            cache.mkdir(mode=0o700)
            times = {}
            for which in ("cold", "warm"):
                t0 = time.perf_counter()
                r = subprocess.run([sys.executable, __file__, "--one", "current", "--robot", args.robot,
                                    "--duration", str(args.duration), "--out", f"{tmp}/{which}"],
                                   env={**os.environ, "POECAL_CACHE": str(cache)}, capture_output=True, text=True)
                wall = time.perf_counter() - t0
                if r.returncode:
                    sys.exit(f"the {which} plan failed: {r.stderr.strip().splitlines()[-1:]}")
                d = json.loads(Path(tmp, which, "plan.json").read_text())
                times[which] = wall
                print(f"  {rep + 1} {which:5s} {wall:8.1f} s whole  {d['plan_time_s']:8.1f} s planning   "
                      f"predicted {d['predicted']['plan']['random_rms_mm']:.3f} mm"
                      + (f"   {wall / times['cold']:.2f}x the first" if which == "warm" else ""))
    return 0


def one_or_two_processes(args) -> int:
    """The current planner on one process (glibc's allocator as it comes, then with the heap's top kept) and on
    two, each a fresh process timed whole."""
    print(f"{args.robot}: a whole {args.duration:g} s plan, each a fresh process (whole process; the planner's own "
          "time; the predicted random-configuration error)")
    first = None
    for which in ("one-process-glibc", "one-process", "current"):
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            r = subprocess.run([sys.executable, __file__, "--one", which, "--robot", args.robot, "--duration",
                                str(args.duration), "--out", f"{tmp}/plan"], capture_output=True, text=True)
            wall = time.perf_counter() - t0
            if r.returncode:
                sys.exit(f"the {which} plan failed: {r.stderr.strip().splitlines()[-1:]}")
            d = json.loads(Path(tmp, "plan", "plan.json").read_text())
        first = first or wall
        label = {"one-process-glibc": "one process, glibc's heap", "one-process": "one process, heap top kept",
                 "current": "two processes (default)"}[which]
        print(f"  {label:28s} {wall:7.1f} s whole  {d['plan_time_s']:7.1f} s planning  {first / wall:5.2f}x   "
              f"predicted {d['predicted']['plan']['random_rms_mm']:.6f} mm")
    return 0


def one_plan(args) -> int:
    """``poecal plan`` in this process, as the earlier planner (IPOPT's defaults for the quasi-Newton update and
    MUMPS's workspace; the caller sets POECAL_NO_COMPILE), the current one, or the current one in one process
    (with or without the heap's top kept)."""
    from poecal.cli import main as cli
    from poecal.planning import excitation

    from poecal import memory

    if args.one == "earlier":
        for k in ("ipopt.limited_memory_aug_solver", "ipopt.mumps_mem_percent"):
            excitation.IPOPT_OPTIONS.pop(k)
    if args.one == "one-process-glibc":
        memory.keep_heap_top = lambda *a: False  # (the planner asks through the module)
    workers = ["--workers", "1"] if args.one.startswith("one-process") else []
    return cli(["plan", "--robot", args.robot, "--duration", str(args.duration), "--out", args.out, *workers])


if __name__ == "__main__":
    sys.exit(main())
