"""Soles that move with their load, on physics walks where the truth is known (MuJoCo; TALOS, Unitree G1).

For each robot and seed: 30 s of the default circle walk of the robot deformed (``--actual random``) under MuJoCo with the
paper's odometry noise; the rigid fit (fixed soles) and the fit with each sole moving linearly with its measured
wrench (:mod:`poecal.estimation.contact`, ``--contact on``), both scored against the truth on a held-out 30 s
kinematic walk of the same robot. Then the question a better estimator could not get around: is the truth the
best explanation of the walk? The cost (no prior) at the true links with the best sole matrices for them, against
the cost at the fitted links and matrices. When the fitted links, millimetres off, explain the walk better than
the true ones, no estimator can find the truth from this walk's data alone: the soles' motion and the legs'
kinematics are not told apart.

    python studies/physics_contact.py [--robots talos g1] [--seeds 1 2 3] [--out results/physics_contact]

writes ``physics_contact.parquet`` and prints the table quoted in the README (about 1 minute per seed).
"""

from __future__ import annotations

import argparse
import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from poecal import datasets, options
from poecal import simulate as S
from poecal.estimation import contact, evaluate, solve
from poecal.estimation.pipeline import Inputs, prepare
from poecal.estimation.problem import Problem
from poecal.geometry.robot import Robot
from poecal.physics.walk import CONTACT_COLUMNS, simulate_physics
from poecal.walking.data import read_wrenches


def best_contact_at(prob: Problem, links: np.ndarray) -> tuple[np.ndarray, float]:
    """The sole matrices that minimise the cost with the links held at ``links`` (Gauss-Newton on them alone),
    and that cost."""
    P = prob.model.n_params
    p = np.r_[links, np.zeros(len(prob.names) - P)]
    ws = prob.workspace()
    for _ in range(6):
        lin = prob.linearise(p, ws)
        p[P:] -= np.linalg.lstsq(lin.A[:, P:], lin.z, rcond=None)[0]
    return p, prob.cost(p, ws)


def one_seed(name: str, robot: Robot, seed: int, folder: Path) -> dict:
    sim = simulate_physics(robot, S.Gait(duration_s=30.0), S.Noise.preset("paper"), seed=seed,
                           actual=S.random_actual(robot.model, seed))
    S.write(sim, folder)
    inputs = Inputs(robot=robot.spec, joints=folder / "joints.csv", poses=folder / "camera.tum",
                    pairs=options.PairOptions(contacts=CONTACT_COLUMNS, contact_threshold=30.0))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        prep = prepare(inputs)
    wrenches = read_wrenches(folder / "foot_wrenches.csv")
    held = S.simulate(robot, S.Gait(duration_s=30.0), S.Noise(), seed=seed + 100, actual=sim.actual)
    settings = solve.Settings()
    P = robot.model.n_params
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        rigid = solve.fit(robot.model, prep.observations, settings)
        obs = contact.observations(prep, wrenches)
        moving = solve.fit(robot.model, obs, settings)
    prob = Problem.build(robot.model, obs, settings.sigma_rot_rad, settings.sigma_trans_m, None, settings.compiled)
    _, at_truth = best_contact_at(prob, sim.actual)
    at_fit = prob.cost(moving.params, prob.workspace())
    fixed_prob = Problem.build(robot.model, prep.observations, settings.sigma_rot_rad, settings.sigma_trans_m)
    def held_out(p):
        return float(evaluate.walk_errors(held, p)[0].mean())

    return dict(robot=name, seed=seed, pairs=int(prep.observations.total), nominal_mm=held_out(robot.model.nominal),
                rigid_mm=held_out(rigid.params), rigid_sigma=rigid.sigma_scale,
                moving_mm=held_out(moving.params[:P]), moving_sigma=moving.sigma_scale,
                rigid_cost_at_truth=fixed_prob.cost(sim.actual, fixed_prob.workspace()),
                rigid_cost_at_fit=fixed_prob.cost(rigid.params, fixed_prob.workspace()),
                moving_cost_at_truth=at_truth, moving_cost_at_fit=at_fit, noise_cost=3.0 * prep.observations.total)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--robots", nargs="+", default=["talos", "g1"])
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    ap.add_argument("--out", default="results/physics_contact")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for name in args.robots:
        robot = Robot.load(datasets.robot_spec(name))
        for seed in args.seeds:
            with tempfile.TemporaryDirectory() as tmp:
                rows.append(one_seed(name, robot, seed, Path(tmp) / "walk"))
            print(f"{name} seed {seed} done", flush=True)
    table = pd.DataFrame(rows)
    table.to_parquet(out / "physics_contact.parquet")
    with pd.option_context("display.width", 220, "display.max_columns", 30, "display.precision", 4):
        print(table.to_string(index=False))


if __name__ == "__main__":
    main()
