"""``poecal demo``: the paper's experiment end to end on the shipped DYROS-JET model.

Simulate the 15 s circle walk with Table I's actual parameters and the paper's noise; detect support,
synchronise, pair, calibrate both legs; evaluate against the truth on the training pairs, on a held-out walk
(another seed: other step lengths and noise) and on random leg configurations; write the report.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

import numpy as np

from . import calibrate, datasets, evaluate, report, solve
from . import simulate as sim_mod

#: The paper's uniform increment noise (+-0.1 mrad, +-0.2 mm) has these standard deviations.
PAPER_STD = (2e-4 / np.sqrt(3), 1e-4 / np.sqrt(3))


def run(out: str | os.PathLike = "poecal-demo", duration_s: float = 15.0, seed: int = 1, solver: str = "gn",
        progress: Callable[[str], None] | None = None) -> dict:
    t0 = time.perf_counter()
    say = progress or (lambda _m: None)
    out = Path(out)
    robot = sim_mod.Robot.load(sim_mod.RobotSpec.from_dir(datasets.path("dyros_jet")))
    gait = sim_mod.Gait(duration_s=duration_s)
    say(f"simulating DYROS-JET: {duration_s:g} s circle walk, Table I actual parameters, paper noise")
    sim = sim_mod.simulate(robot, gait, sim_mod.Noise.preset("paper"), seed=seed)
    inputs_dir = out / "inputs"
    sim_mod.write(sim, inputs_dir)
    inputs = calibrate.Inputs(urdf=inputs_dir / "nominal.urdf", joints=inputs_dir / "joints.csv",
                              poses=inputs_dir / "camera.tum", left_foot=robot.spec.left_foot,
                              right_foot=robot.spec.right_foot, camera=robot.spec.camera, pelvis=robot.spec.pelvis)
    settings = solve.Settings(solver=solver, sigma_trans_m=PAPER_STD[0], sigma_rot_rad=PAPER_STD[1])
    say("support detection, synchronisation, pairs")
    prep = calibrate.prepare(inputs)
    say(f"{prep.walking.summary['pairs']['left']} left / {prep.walking.summary['pairs']['right']} right pairs; "
        "calibrating (the first run builds the CasADi functions)")
    result = solve.calibrate(prep.model, prep.observations, settings, progress=say)
    calibrate.check_result(result)
    say("evaluating on a held-out walk and on random configurations")
    held = sim_mod.simulate(robot, gait, sim_mod.Noise(), seed=seed + 1)
    h_cal, h_nom = evaluate.walk_errors(held, result.params)[0], evaluate.walk_errors(held, robot.model.nominal)[0]
    r_cal = evaluate.random_configuration_errors(robot, result.params, sim.actual, n=500)
    r_nom = evaluate.random_configuration_errors(robot, robot.model.nominal, sim.actual, n=500)
    train_cal = calibrate.pairs_table(prep, result)
    evaluation = {
        "training": {"nominal_mm": float(train_cal.err_pos_mm_nominal.mean()),
                     "calibrated_mm": float(train_cal.err_pos_mm_calibrated.mean())},
        "held-out walk": {"nominal_mm": float(h_nom.mean()), "calibrated_mm": float(h_cal.mean())},
        "random configurations": {"nominal_mm": float(r_nom.mean()), "calibrated_mm": float(r_cal.mean())},
    }
    summ = calibrate.write_results(out, prep, result, settings, time.perf_counter() - t0, actual=sim.actual,
                                   extra_summary={"evaluation": evaluation, "demo": {"seed": seed,
                                                                                      "duration_s": duration_s}})
    say("writing the report")
    report.render(out)
    summ["wall_time_s"] = time.perf_counter() - t0
    return summ
