"""What change can the on-board monitor see, and how fast? DYROS-JET deformed at random (+-5 mm / +-10 mrad,
seeds 1-N), calibrated from a 60 s circle walk, then a 120 s walk (independent noise) whose robot changes at
40 s by one joint-origin change of a given size; the walk replayed through :mod:`poecal.streaming` as
``poecal monitor`` does, with the calibration's posterior covariance and default settings. Per trial: detected or
not, the delay in single-support phases and seconds, whether the changed joint is named first, and the false
alarms before the change.

    python studies/monitor_detection.py [--seeds 5] [--out results/monitor_detection]
    python studies/monitor_detection.py --robot talos --changes leg_right_5_joint.wz:0.01,0.02 --seeds 3
    python studies/monitor_detection.py --hour dyros_jet:1 dyros_jet:2 talos:1   # false alarms in an hour
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

from poecal import datasets
from poecal import simulate as S
from poecal.estimation import solve, streaming
from poecal.estimation.prior import START_STD, Groups
from poecal.estimation.residual import weights
from poecal.jobs import calibrate, monitor, simulation
from poecal.robot import Robot

SIGMA = dict(sigma_trans_m=2e-4 / np.sqrt(3), sigma_rot_rad=1e-4 / np.sqrt(3))
CHANGES = [("R_AnklePitch.wz", v) for v in (0.002, 0.005, 0.01, 0.02)] + \
          [("L_KneePitch.vz", v) for v in (0.001, 0.003, 0.01, 0.02)]
CHANGE_AT_S = 40.0


def calibrated_monitor(robot: Robot, seed: int) -> tuple[np.ndarray, streaming.Monitor]:
    """The robot deformed at random (``seed``), calibrated from a 60 s walk, and its monitor (default settings,
    the calibration's posterior covariance)."""
    actual = S.random_actual(robot.model, seed)
    train = S.simulate(robot, S.Gait(duration_s=60), S.Noise.preset("paper"), seed=seed, actual=actual)
    prep = calibrate.prepare_logs(robot, train.joint_log(), train.pose_log())
    res = solve.fit(prep.model, prep.observations, solve.Settings(**SIGMA))
    component = Groups.make("component", robot.model.param_names)
    return actual, streaming.Monitor(robot.model, res.params, res.covariance,
                                     weights(SIGMA["sigma_rot_rad"], SIGMA["sigma_trans_m"]) / res.sigma_scale,
                                     component.expand(component.of(*START_STD)))


def trial(robot: Robot, seed: int, name: str, amount: float) -> dict:
    actual, mon = calibrated_monitor(robot, seed)
    changed = simulation.changed_parameters(robot, actual, {name: amount})
    walk = S.simulate(robot, S.Gait(duration_s=120), S.Noise.preset("paper"), seed=seed + 1000, actual=actual,
                      change=(CHANGE_AT_S, changed))
    state = streaming.MonitorState.start(mon)
    table = calibrate.prepare_logs(robot, walk.joint_log(), walk.pose_log()).walking.pairs
    false_alarms, delay, named, t_alarm = 0, None, False, np.nan
    after = 0
    t0 = time.perf_counter()
    rows = monitor.phases(table)
    for idx in rows:
        sel = table.select(idx)
        foot = str(sel.foot[0])
        qa, qb, dg = sel.arrays(robot.model.chains[foot].joint_names)
        rep = streaming.update(mon, state, {foot: qa}, {foot: qb}, {foot: dg})
        is_after = sel.t_b_s.max() > CHANGE_AT_S
        after += int(is_after)
        if rep.alarm and not is_after:
            false_alarms += 1
        if rep.alarm and is_after and delay is None:
            delay, t_alarm = after, float(sel.t_a_s.min())
            named = bool(rep.changed_joints) and rep.changed_joints[0] == name.rsplit(".", 1)[0]
    return {"seed": seed, "parameter": name, "amount": amount, "detected": delay is not None,
            "delay_phases": delay if delay is not None else np.nan, "delay_s": t_alarm - CHANGE_AT_S,
            "named_first": named, "false_alarms_before": false_alarms, "phases": len(rows),
            "per_phase_ms": (time.perf_counter() - t0) / len(rows) * 1e3}


def unchanged_hour(name: str, seed: int) -> dict:
    """An hour of walking of an unchanged robot replayed against its calibration: the false alarms."""
    robot = Robot.load(datasets.robot_spec(name))
    actual, mon = calibrated_monitor(robot, seed)
    walk = S.simulate(robot, S.Gait(duration_s=3600), S.Noise.preset("paper"), seed=seed + 777, actual=actual)
    table = calibrate.prepare_logs(robot, walk.joint_log(), walk.pose_log()).walking.pairs
    state = streaming.MonitorState.start(mon)
    alarms, ratios = 0, []
    t0 = time.perf_counter()
    for idx in monitor.phases(table):
        sel = table.select(idx)
        foot = str(sel.foot[0])
        qa, qb, dg = sel.arrays(robot.model.chains[foot].joint_names)
        rep = streaming.update(mon, state, {foot: qa}, {foot: qb}, {foot: dg})
        alarms += int(rep.alarm)
        ratios.append(rep.statistic / max(rep.dof, 1))
    return {"robot": name, "seed": seed, "phases": state.phases, "alarms": alarms,
            "statistic_over_dof": float(np.mean(ratios)),
            "per_phase_ms": (time.perf_counter() - t0) / state.phases * 1e3}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--hour", nargs="+", metavar="ROBOT:SEED", default=None,
                    help="instead: an hour of walking of each unchanged robot, e.g. dyros_jet:1 talos:1")
    ap.add_argument("--robot", default="dyros_jet")
    ap.add_argument("--changes", nargs="+", metavar="PARAMETER:AMOUNT,...", default=None,
                    help="instead of the DYROS-JET set, e.g. leg_right_5_joint.wz:0.01,0.02 (m, rad)")
    ap.add_argument("--out", default="results/monitor_detection")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.hour:
        for item in args.hour:
            name, _, seed = item.partition(":")
            print(unchanged_hour(name, int(seed or 1)), flush=True)
        return 0
    robot = Robot.load(datasets.robot_spec(args.robot))
    changes = CHANGES if not args.changes else [
        (item.partition(":")[0], float(v)) for item in args.changes for v in item.partition(":")[2].split(",")]
    rows = []
    t0 = time.perf_counter()
    for name, amount in changes:
        for seed in range(1, args.seeds + 1):
            rows.append(trial(robot, seed, name, amount))
            r = rows[-1]
            print(f"{name} +{amount:g}: seed {seed} detected {r['detected']} after {r['delay_phases']} phases "
                  f"({r['delay_s']:.1f} s), named first {r['named_first']}, false alarms before "
                  f"{r['false_alarms_before']}", flush=True)
    df = pd.DataFrame(rows)
    df.to_parquet(out / "monitor_detection.parquet")
    table = df.groupby(["parameter", "amount"]).agg(
        detected=("detected", "mean"), delay_phases=("delay_phases", "median"), delay_s=("delay_s", "median"),
        named_first=("named_first", "mean"), false_alarms=("false_alarms_before", "sum"))
    with pd.option_context("display.width", 160, "display.precision", 3):
        print(table.reset_index().to_string(index=False))
    print(f"wrote {out}/monitor_detection.parquet in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
