"""Wall time of the full calibration of the paper's 15 s DYROS-JET walk (both legs), per solver, against
scipy.optimize.least_squares with finite-difference Jacobians on the same residuals, in one run. The
solvers use the compiled kernel (poecal.estimation.compiled, built and cached before timing).

Run by hand: ``python benchmarks/calibration.py``. Prints a table; asserts nothing.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

from poecal.estimation import compiled, evaluate, residual, solve  # noqa: E402
from poecal.estimation.pipeline import prepare_logs
from poecal.options import DEFAULT_MAX_STD  # noqa: E402
from poecal import simulate as S  # noqa: E402
from poecal.geometry.robot import Robot, RobotSpec  # noqa: E402

REPO = Path(__file__).resolve().parent.parent
SIGMA = dict(sigma_rot_rad=1e-4 / np.sqrt(3), sigma_trans_m=2e-4 / np.sqrt(3))


def best_of(fn, repeat=3):
    times, out = [], None
    for _ in range(repeat):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), out


def held_out_mm(robot, params):
    """Mean error of all within-phase frame pairs of an independent noise-free walk (true joint angles)."""
    return float(evaluate.walk_errors(S.simulate(robot, S.Gait(), S.Noise(), seed=2), params)[0].mean())


def random_mm(robot, params, actual):
    """Mean error on random pairs of leg configurations within the joint limits (outside the training motion)."""
    return float(evaluate.random_configuration_errors(robot, params, actual, n=400, seed=10).mean())


def main():
    robot = Robot.load(RobotSpec.from_dir(REPO / "datasets" / "dyros_jet"))
    sim = S.simulate(robot, S.Gait(), S.Noise.preset("paper"), seed=1)
    obs = prepare_logs(robot, sim.joint_log(), sim.pose_log()).observations
    model = robot.model
    counts = {k: v[0].shape[0] for k, v in obs.pairs.items()}
    print(f"DYROS-JET 15 s circle walk, paper noise: {counts['left']} + {counts['right']} pairs, "
          f"{model.n_params} parameters")

    t = time.perf_counter()
    solve.fit(model, obs, solve.Settings(**SIGMA))
    build_gn = time.perf_counter() - t
    t = time.perf_counter()
    solve.fit(model, obs, solve.Settings(solver="ipopt", **SIGMA))
    build_ipopt = time.perf_counter() - t

    rows = []
    for solver in ("gn", "lm", "ipopt"):
        dt, res = best_of(lambda: solve.fit(model, obs, solve.Settings(solver=solver, **SIGMA)))
        rows.append((f"{solver} (default prior)", dt, res.cost_final, res.iterations, held_out_mm(robot, res.params),
                     random_mm(robot, res.params, sim.actual)))
    dt, res = best_of(lambda: solve.fit(model, obs, solve.Settings(max_std=DEFAULT_MAX_STD, **SIGMA)))
    rows.append(("gn, truncated at 3 mm", dt, res.cost_final, res.iterations, held_out_mm(robot, res.params),
                 random_mm(robot, res.params, sim.actual)))

    # the same whitened residuals for scipy, Jacobian by finite differences (what many toolboxes do)
    w = residual.weights(SIGMA["sigma_rot_rad"], SIGMA["sigma_trans_m"])

    def fun(p):
        rs = [residual.relative_residuals(model.chains[f], qa, qb, dg, p, jacobian=False) * w
              for f, (qa, qb, dg) in obs.pairs.items()]
        return np.concatenate(rs).ravel()

    def scipy_fit():
        return scipy.optimize.least_squares(fun, model.nominal.copy(), jac="2-point", method="trf", x_scale="jac",
                                            xtol=1e-12, ftol=1e-12, gtol=1e-12)

    dt_fd, fd = best_of(scipy_fit, repeat=1)
    rows.append(("scipy least_squares, FD", dt_fd, 0.5 * float(fd.fun @ fd.fun), fd.nfev, held_out_mm(robot, fd.x),
                 random_mm(robot, fd.x, sim.actual)))

    # the same, with poecal's compiled kernel as the residual (a far faster residual than most toolboxes have)
    def fun_compiled(p):
        rs = []
        for f, (qa, qb, dg) in obs.pairs.items():
            E, _ = compiled.factor_function(model.chains[f])(p)
            rs.append(compiled.evaluate_kernel(model.chains[f], qa, qb, dg, np.asarray(E))[0] * w)
        return np.concatenate(rs).ravel()

    dt_fdc, fdc = best_of(lambda: scipy.optimize.least_squares(fun_compiled, model.nominal.copy(), jac="2-point",
                                                               method="trf", x_scale="jac", xtol=1e-12,
                                                               ftol=1e-12, gtol=1e-12), repeat=1)
    rows.append(("scipy FD, compiled residual", dt_fdc, 0.5 * float(fdc.fun @ fdc.fun), fdc.nfev,
                 held_out_mm(robot, fdc.x), random_mm(robot, fdc.x, sim.actual)))

    # per-pair residual + 6x90 Jacobian through Function.map
    qa, qb, dg = obs.pairs["left"]
    chain = model.chains["left"]
    reps = 20
    residual.relative_residuals(chain, qa, qb, dg, model.nominal)
    t = time.perf_counter()
    for _ in range(reps):
        residual.relative_residuals(chain, qa, qb, dg, model.nominal)
    per_pair_us = (time.perf_counter() - t) / (reps * qa.shape[0]) * 1e6

    print(f"one-time build (first calibration of this robot): gn {build_gn:.2f} s, ipopt {build_ipopt:.2f} s")
    print(f"residual + Jacobian per pair (SX virtual machine, Function.map): {per_pair_us:.1f} us; the compiled "
          "kernel: see benchmarks/kernels.py")
    print()
    print(f"nominal model: held-out walk {held_out_mm(robot, model.nominal):.3f} mm, random configurations "
          f"{random_mm(robot, model.nominal, sim.actual):.1f} mm")
    print(f"{'solver':26s} {'wall time [s]':>13s} {'speed-up':>9s} {'final cost':>11s} {'iters/evals':>12s} "
          f"{'held-out [mm]':>14s} {'random [mm]':>12s}")
    for name, dt, cost, it, held, rnd in rows:
        print(f"{name:26s} {dt:13.3f} {dt_fd / dt:8.1f}x {cost:11.2f} {it:12d} {held:14.3f} {rnd:12.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
