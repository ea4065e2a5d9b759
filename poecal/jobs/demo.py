"""``poecal demo``: the paper's experiment end to end on the shipped DYROS-JET model.

Simulate the 15 s circle walk with Table I's actual parameters and the paper's noise; detect support,
synchronise, pair, calibrate both legs; evaluate against the truth on the training pairs, on a held-out walk
(another seed: other step lengths and noise) and on random leg configurations; write the result folder with
the simulated inputs (``inputs/``) and the report.
"""

from __future__ import annotations

import os
import time
from pathlib import Path
from typing import Callable

from .. import datasets
from .. import simulate as sim_mod
from ..estimation import evaluate, solve
from ..estimation.calibration import check_result
from ..estimation.pipeline import pair_errors, prepare_logs
from ..geometry import urdf
from ..geometry.robot import Robot
from ..options import PAPER_NOISE_STD_ROT_RAD, PAPER_NOISE_STD_TRANS_M
from ..outputs import plans, results, tables
from ..outputs.summary import WalkingSummary
from ..planning.options import PlanOptions
from ..planning.schedule import describe, plan as make_plan

__all__ = ["run", "same_command"]



def run(out: str | os.PathLike = "poecal-demo", duration_s: float = 15.0, seed: int = 1, solver: str = "gn",
        progress: Callable[[str], None] | None = None, plan: bool = False) -> WalkingSummary:
    """The demo into ``out``; with ``plan``, also a ``poecal plan`` motion of the same duration, executed by the
    same actual robot with the same noise and calibrated the same way (``plan/`` in the result folder, its
    errors beside the walk's in the summary's ``evaluation``)."""
    t0 = time.perf_counter()
    say = progress or (lambda _m: None)
    results.check_destination(out, kind="walking")
    robot = Robot.load(datasets.robot_spec("dyros_jet"))
    gait = sim_mod.Gait(duration_s=duration_s)
    say(f"simulating DYROS-JET: {duration_s:g} s circle walk, Table I actual parameters, paper noise")
    sim = sim_mod.simulate(robot, gait, sim_mod.Noise.preset("paper"), seed=seed)
    settings = solve.Settings(solver=solver, sigma_trans_m=PAPER_NOISE_STD_TRANS_M, sigma_rot_rad=PAPER_NOISE_STD_ROT_RAD)
    say("support detection, synchronisation, pairs")
    prep = prepare_logs(robot, sim.joint_log(), sim.pose_log())
    c = prep.walking.summary["pairs"]
    say(f"{c['left']} left / {c['right']} right pairs; calibrating (the first run builds the kernels)")
    result = solve.fit(prep.model, prep.observations, settings, progress=say)
    check_result(result)
    say("evaluating on a held-out walk and on random configurations")
    held = sim_mod.simulate(robot, gait, sim_mod.Noise(), seed=seed + 1)
    table = evaluate.truth_table(robot, result.params, result.covariance, held, sim.actual, n_random=500)
    h_nom, h_cal = (table[c][table["kind"] == "held-out walk"] for c in ("err_pos_mm_nominal", "err_pos_mm_calibrated"))
    r_nom, r_cal = (table[c][table["kind"] == "random configurations"]
                    for c in ("err_pos_mm_nominal", "err_pos_mm_calibrated"))
    train_nom, train_cal = (pair_errors(prep, p)[0] for p in (robot.model.nominal, result.params))
    evaluation = {
        "training": {"nominal_mm": float(train_nom.mean()), "calibrated_mm": float(train_cal.mean())},
        "held-out walk": {"nominal_mm": float(h_nom.mean()), "calibrated_mm": float(h_cal.mean())},
        "random configurations": {"nominal_mm": float(r_nom.mean()), "calibrated_mm": float(r_cal.mean())},
    }
    planned = None
    if plan:
        planned = _from_plan(robot, duration_s, seed, settings, sim.actual, held, say)
        ptable = planned["table"]
        for kind in ("held-out walk", "random configurations"):
            evaluation[kind]["calibrated_from_plan_mm"] = float(
                ptable["err_pos_mm_calibrated"][ptable["kind"] == kind].mean())

    def inputs(stage: Path) -> list[str]:
        sim_mod.write(sim, stage / "inputs")
        if planned is None:
            return ["inputs"]
        plans.write_files(stage / "plan", robot, planned["plan"], planned["summary"])
        urdf.export(robot.model, planned["params"], stage / "plan" / "calibrated.urdf")  # the plan's calibration
        return ["inputs", "plan"]

    say("writing the result and the report")
    return tables.write_results(out, prep, result, settings, t0, actual=sim.actual,
                                   extra_summary={"evaluation": evaluation,
                                                  "demo": {"seed": seed, "duration_s": duration_s, "plan": plan,
                                                           "same_as": same_command(duration_s, seed, solver)}},
                                   extra_files=inputs, evaluation=table)


def _from_plan(robot: Robot, duration_s: float, seed: int, settings: solve.Settings, actual, held, say) -> dict:
    """Plan a motion of ``duration_s``, execute it on the actual robot with the paper's noise, calibrate."""
    options = PlanOptions(duration_s=duration_s, seed=seed)
    say(f"planning a {duration_s:g} s calibration motion (poecal plan)")
    planned = make_plan(robot, options, say)
    summary = describe(robot, planned, options)
    say("executing the plan on the actual robot (paper noise) and calibrating from it")
    psim = sim_mod.simulate_motion(robot, planned.motion, sim_mod.Noise.preset("paper"), seed=seed, actual=actual)
    prep = prepare_logs(robot, psim.joint_log(), psim.pose_log())
    result = solve.fit(prep.model, prep.observations, settings)
    check_result(result)
    table = evaluate.truth_table(robot, result.params, result.covariance, held, actual, n_random=500)
    return {"plan": planned, "summary": summary, "table": table, "params": result.params}


def same_command(duration_s: float, seed: int, solver: str) -> str:
    """The ``poecal calibrate`` command that gives this demo's calibration from its ``inputs/``."""
    return ("poecal calibrate --urdf inputs/nominal.urdf --joints inputs/joints.csv --poses inputs/camera.tum "
            "--left-foot L_Sole --right-foot R_Sole --camera Camera --pelvis base_link "
            f"--noise-std {PAPER_NOISE_STD_TRANS_M * 1e3:.17g}mm,{PAPER_NOISE_STD_ROT_RAD * 1e3:.17g}mrad --solver {solver} --out OUT")
