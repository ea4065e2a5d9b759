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

from . import calibrate, datasets, evaluate, pairs, report, solve, urdf
from . import simulate as sim_mod

#: The paper's uniform increment noise (+-0.1 mrad, +-0.2 mm) has these standard deviations.
PAPER_STD = (2e-4 / np.sqrt(3), 1e-4 / np.sqrt(3))


def held_out(robot: sim_mod.Robot, sim: sim_mod.Simulation, params) -> tuple[np.ndarray, np.ndarray]:
    """Position errors (mm) of every frame pair within each single-support phase of ``sim`` (true joint
    angles) against its actual model: (calibrated ``params``, nominal)."""
    cal, nom = [], []
    for foot in ("left", "right"):
        chain = robot.model.chains[foot]
        cols = [robot.joint_names.index(j) for j in chain.joint_names]
        st = sim.stance == foot
        phase = np.where(st, np.cumsum(np.r_[1, np.diff(st.astype(int)) != 0]), -1)
        idx = pairs.frame_pairs(phase, np.arange(st.size), sim.camera_time_s, "span", max_span_s=10.0)
        qa, qb = sim.truth_q[idx[:, 0]][:, cols], sim.truth_q[idx[:, 1]][:, cols]
        cal.append(evaluate.model_errors(chain, qa, qb, params, sim.actual)[0])
        nom.append(evaluate.model_errors(chain, qa, qb, robot.model.nominal, sim.actual)[0])
    return np.concatenate(cal), np.concatenate(nom)


def random_configurations(robot: sim_mod.Robot, params, actual, n: int = 500, seed: int = 0):
    """Position errors (mm) on random pairs of leg configurations within the joint limits."""
    cal, nom = [], []
    for k, foot in enumerate(("left", "right")):
        chain = robot.model.chains[foot]
        lim = urdf.joint_limits(robot.description, chain.joint_names)
        qa = evaluate.random_configurations(lim, n, seed + 2 * k)
        qb = evaluate.random_configurations(lim, n, seed + 2 * k + 1)
        cal.append(evaluate.model_errors(chain, qa, qb, params, actual)[0])
        nom.append(evaluate.model_errors(chain, qa, qb, robot.model.nominal, actual)[0])
    return np.concatenate(cal), np.concatenate(nom)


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
    h_cal, h_nom = held_out(robot, held, result.params)
    r_cal, r_nom = random_configurations(robot, result.params, sim.actual)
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
