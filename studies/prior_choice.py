"""Leave-phases-out cross-validation against the evidence for choosing the prior scale: DYROS-JET, 15 s circle,
paper noise, random +-5 mm / +-10 mrad deformations, 3 seeds; 5 folds of whole support phases, six fixed scales
(rotations at twice the translation std); each choice scored on an independent walk against the truth.

    python studies/prior_choice.py
"""
import time
from dataclasses import replace
import numpy as np
from poecal import simulate as S, datasets
from poecal.estimation import evaluate
from poecal.geometry.robot import Robot
from poecal.estimation.pipeline import prepare_logs, pair_errors
from poecal.estimation import solve
from poecal.estimation.problem import Observations
SIG = dict(sigma_rot_rad=1e-4/np.sqrt(3), sigma_trans_m=2e-4/np.sqrt(3))
robot = Robot.load(datasets.robot_spec("dyros_jet"))
scales = [1.0, 1.5, 2.0, 3.0, 4.0, 6.0]
rows = []
for seed in range(3):
    actual = S.random_actual(robot.model, seed)
    sim = S.simulate(robot, S.Gait(), S.Noise.preset("paper"), seed=seed, actual=actual)
    prep = prepare_logs(robot, sim.joint_log(), sim.pose_log())
    held = S.simulate(robot, S.Gait(), S.Noise(), seed=seed + 500, actual=actual)
    def truth(p): return float(evaluate.walk_errors(held, p)[0].mean())
    t = prep.walking.pairs
    phases = np.unique(t.phase)
    folds = np.array_split(np.random.default_rng(seed).permutation(phases), 5)
    t0 = time.perf_counter()
    cv = {}
    for s in scales:
        errs = []
        for f in folds:
            test = np.isin(t.phase, f)
            wd_train = replace(prep.walking, pairs=t.select(~test))
            obs = Observations.from_walking(wd_train, robot.model)
            res = solve.fit(robot.model, obs, solve.Settings(prior=(s * 1e-3, 2 * s * 1e-3), **SIG))
            sub = replace(prep, walking=replace(prep.walking, pairs=t.select(test)))
            errs.append(pair_errors(sub, res.params)[0])
        cv[s] = float(np.concatenate(errs).mean())
    t_cv = time.perf_counter() - t0
    best_cv = min(cv, key=cv.get)
    fixed = {s: truth(solve.fit(robot.model, prep.observations, solve.Settings(prior=(s * 1e-3, 2 * s * 1e-3), **SIG)).params) for s in scales}
    t0 = time.perf_counter()
    ev = solve.fit(robot.model, prep.observations, solve.Settings(**SIG))
    t_ev = time.perf_counter() - t0
    rows.append((seed, fixed[best_cv], truth(ev.params), min(fixed.values()), best_cv, ev.extra["prior_std"]["metre_equivalent"] * 1e3, t_cv, t_ev))
    print(f"seed {seed}: held-out truth error, CV-chosen {fixed[best_cv]:.4f} mm (scale {best_cv} mm), evidence {truth(ev.params):.4f} mm "
          f"(scale {rows[-1][5]:.2f} mm), best of sweep {min(fixed.values()):.4f} mm; time CV {t_cv:.1f} s, evidence {t_ev:.2f} s", flush=True)
r = np.array([x[1:4] for x in rows])
print("ratio to best: CV", np.round(r[:, 0] / r[:, 2], 3), "evidence", np.round(r[:, 1] / r[:, 2], 3))
