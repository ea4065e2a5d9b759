"""Does a walking calibration make the robot's next motions worse? Trained on a 15 s walk of one pattern
(circle, straight, turn; paper noise), its errors on 15 s walks of the other two patterns (other noise seeds, the
same deformed robot) and on random leg configurations, against the truth, as a ratio to the nominal model's.
Robots DYROS-JET, TALOS and G1, three seeds each, deformed at random (+-5 mm / +-10 mrad per joint origin), and
DYROS-JET also with its Table I deformation; for comparison the posterior mean kept only in the directions the
training walk determines (posterior variance below a tenth of the prior's).

    python studies/generalisation.py [ROBOT ...]
"""

from __future__ import annotations

import sys
import warnings

import numpy as np

from poecal import datasets
from poecal import simulate as S
from poecal.errors import PoecalWarning
from poecal.estimation import evaluate, pipeline, solve
from poecal.estimation.problem import Problem
from poecal.geometry.robot import Robot

PATTERNS = ("circle", "straight", "turn")
SEEDS = (1, 2, 3)


def determined_only(prep, res, settings) -> np.ndarray:
    """The posterior mean with its moves in the directions the walk determines only (shrinkage above 0.9)."""
    prob = Problem.build(prep.model, prep.observations, settings.sigma_rot_rad, settings.sigma_trans_m, None,
                         settings.compiled)
    A = prob.linearise(res.params, prob.workspace()).A
    tau, nom = res.prior_std, prep.model.nominal
    _, sig, Vt = np.linalg.svd(A * tau[None, :] / res.sigma_scale, full_matrices=False)
    V = Vt[sig**2 / (sig**2 + 1.0) > 0.9].T
    return nom + tau * (V @ (V.T @ ((res.params - nom) / tau)))


def ratios(robot: Robot, deformation: str) -> dict:
    settings = solve.Settings()
    out: dict = {}
    for seed in SEEDS:
        actual = robot.actual_parameters() if deformation == "table" else S.random_actual(robot.model, 100 + seed)
        tests = {p: S.simulate(robot, S.Gait(duration_s=15, pattern=p), S.Noise.preset("paper"), seed=50 + seed,
                               actual=actual) for p in PATTERNS}
        r0 = evaluate.random_configuration_errors(robot, robot.model.nominal, actual).mean()
        for train in PATTERNS:
            sim = S.simulate(robot, S.Gait(duration_s=15, pattern=train), S.Noise.preset("paper"), seed=seed,
                             actual=actual)
            prep = pipeline.prepare_logs(robot, sim.joint_log(), sim.pose_log())
            res = solve.fit(prep.model, prep.observations, settings)
            for how, p in (("calibrated", res.params), ("determined only", determined_only(prep, res, settings))):
                for test, tsim in tests.items():
                    if test != train:
                        e = evaluate.walk_errors(tsim, p)[0].mean() / evaluate.walk_errors(tsim, robot.model.nominal)[0].mean()
                        out.setdefault((how, train, test), []).append(e)
                out.setdefault((how, train, "random"), []).append(
                    evaluate.random_configuration_errors(robot, p, actual).mean() / r0)
    return out


def main(names) -> None:
    warnings.simplefilter("ignore", PoecalWarning)
    print("robot      deformation  estimate         trained   tested    error / nominal's (seeds)  mean")
    for name in names:
        robot = Robot.load(datasets.robot_spec(name))
        for deformation in (("random", "table") if robot.spec.actual_parameters is not None else ("random",)):
            for (how, train, test), v in sorted(ratios(robot, deformation).items()):
                flag = "  worse" if max(v) > 1 else ""
                print(f"{name:10s} {deformation:12s} {how:16s} {train:9s} {test:9s} "
                      f"{' '.join(f'{x:.2f}' for x in v):26s} {np.mean(v):.2f}{flag}")


if __name__ == "__main__":
    main(sys.argv[1:] or ["dyros_jet", "talos", "g1"])
