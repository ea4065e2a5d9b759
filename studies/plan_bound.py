"""How far is a ``poecal plan`` motion from what any motion of the same duration could determine? A relaxation of
the planner's problem, solved to optimality: every camera frame pair of the duration may sit anywhere in the
feasible set of single support (postures drawn as the planner draws them: joint limits with the margin, the centre
of mass over the sole, the swing sole above the ground and beside, paper eq. 1) with every joint of the support
chain at the speed bound, no time spent on transfers or lifts, no path joining the pairs, no acceleration or
zero-moment-point bound. By Jensen's inequality a pair whose step lies anywhere in the speed box is worth no more
than a mix of the box's corners, so the candidates are each drawn posture with the 2^(n-1) corner steps.

The A-optimal design over these candidates (weights summing to the duration's pairs; the criterion the planner
reports, the predicted RMS position error on random configurations under the design prior) is convex: the
multiplicative algorithm solves it, and the Frank-Wolfe gap certifies how close it is.

    python studies/plan_bound.py [--robots dyros_jet talos] [--durations 15 30 60 120] [--postures 500]

Prints, per robot and duration, the relaxed optimum and its certified lower bound, as x nominal and in mm (the
planner's ``predicted ... mm RMS`` of ``studies/plan_duration.py`` is on the same scale).
"""

from __future__ import annotations

import argparse
import itertools
import sys
import time

import numpy as np

from poecal import datasets
from poecal.estimation import design, residual
from poecal.geometry.robot import Robot
from poecal.planning import constraints
from poecal.planning import options as plan_options
from poecal.planning import postures as plan_postures


def candidates(robot: Robot, options: plan_options.PlanOptions, postures: int, seed: int) -> np.ndarray:
    """(N, 6, n_params) whitened residual Jacobians of the candidate pairs of both feet."""
    rng = np.random.default_rng(seed)
    stances, _, _ = plan_postures.stance_postures(robot, options)
    names = robot.joint_names
    w = residual.weights(*options.noise)
    out = []
    for side in ("left", "right"):
        cons = constraints.constraint_functions(robot, side, options)
        pool = plan_postures.posture_pool(robot, stances[side], options, cons, rng, postures)
        chain = robot.model.chains[side]
        ic = [names.index(j) for j in chain.joint_names]
        n = chain.n_joints
        J = design.pair_jacobian_function(chain, tuple(float(x) for x in w))
        corners = np.array([s for s in itertools.product((-1.0, 1.0), repeat=n) if s[0] > 0])
        a = np.repeat(pool[:, ic], len(corners), axis=0)
        b = a + np.tile(corners, (pool.shape[0], 1)) * options.velocity_rad_s / options.camera_rate_hz
        out.append(np.asarray(J.map(a.shape[0])(a.T, b.T)).reshape(6, a.shape[0], -1).transpose(1, 0, 2))
    return np.concatenate(out)


def optimal_design(M: np.ndarray, S: np.ndarray, prior_var: np.ndarray, pairs: float, iterations: int = 40):
    """The A-optimal weights of the candidates ``M`` (N, 6, P) summing to ``pairs``: ``tr(S C)`` at the last
    iterate and the best certified lower bound of its optimum (both m^2)."""
    D_inv = np.diag(1.0 / prior_var)
    w = np.full(M.shape[0], pairs / M.shape[0])
    lower = -np.inf
    for _ in range(iterations):
        C = np.linalg.inv(np.einsum("n,nki,nkj->ij", w, M, M) + D_inv)
        f = float(np.trace(S @ C))
        gain = np.einsum("nki,ij,nkj->n", M, C @ S @ C, M)  # minus the gradient of tr(S C) in each weight
        lower = max(lower, f - pairs * gain.max() + w @ gain)  # convexity: f* >= f + min_i g_i (pairs e_i - w)
        w = w * gain / (w @ gain) * pairs
    return f, max(lower, 0.0)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--robots", nargs="+", default=["dyros_jet", "talos"])
    ap.add_argument("--durations", nargs="+", type=float, default=[15.0, 30.0, 60.0, 120.0])
    ap.add_argument("--postures", type=int, default=500, help="feasible postures drawn per foot")
    args = ap.parse_args(argv)
    print("    robot  duration_s  relaxed_mm  relaxed_x_nominal  certified_mm  certified_x_nominal")
    for name in args.robots:
        t0 = time.perf_counter()
        robot = Robot.load(datasets.robot_spec(name))
        options = plan_options.PlanOptions()
        limits = {k: robot.limits(c.joint_names) for k, c in robot.model.chains.items()}
        S = design.random_sensitivity(robot.model, limits, n=200, seed=options.seed)  # the planner's criterion
        prior_var = design.prior_variance(robot.model.param_names, *options.prior)
        nominal = design.predicted_error(S, np.zeros_like(S), prior_var)
        M = candidates(robot, options, args.postures, seed=options.seed)
        for duration in args.durations:
            f, lower = optimal_design(M, S, prior_var, duration * options.camera_rate_hz)
            print(f"{name:>9}  {duration:10.0f}  {np.sqrt(f) * 1e3:10.3f}  {np.sqrt(f) / nominal:17.4f}  "
                  f"{np.sqrt(lower) * 1e3:12.3f}  {np.sqrt(lower) / nominal:19.4f}", flush=True)
        print(f"# {name}: {M.shape[0]} candidate pairs, {time.perf_counter() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
