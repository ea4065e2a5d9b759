"""What change can the on-board monitor see, and how fast? DYROS-JET deformed at random (+-5 mm / +-10 mrad,
seeds 1-N), calibrated from a 60 s circle walk, then a 120 s walk (independent noise) whose robot changes at
40 s by one joint-origin change of a given size; the walk replayed through :mod:`poecal.estimation.streaming` as
``poecal monitor`` does, with the calibration's posterior covariance and default settings. Per trial: detected or
not, the delay in single-support phases and seconds, whether the changed joint is named first, and the false
alarms before the change.

    python studies/monitor_detection.py [--seeds 5] [--out results/monitor_detection]
    python studies/monitor_detection.py --robot talos --changes leg_right_5_joint.wz:0.01,0.02 --seeds 3
    python studies/monitor_detection.py --hour dyros_jet:1 dyros_jet:2 talos:1   # false alarms in an hour
    python studies/monitor_detection.py --versus-batch dyros_jet talos --seeds 3
    python studies/monitor_detection.py --bound dyros_jet talos

``--versus-batch``: the issue's protocol. A 120 s walk whose robot changes at 60 s by 3 mm or 5 mrad on one joint
origin (``VERSUS_BATCH`` per robot); the monitor's model at the end (60 s after the change) against a batch
calibration (the default estimator, from the nominal model) on the walk's pairs after the change, both on a
held-out walk of the changed robot; and the detection delay.

``--bound``: what five phases can show at all. For every joint-origin parameter and a change of 3 mm / 5 mrad, the
non-centrality ``lambda = delta^2 F_kk`` of each window of five consecutive single-support phases (``F`` the
whitened information of the phases' pairs): an oracle that knows which parameter changes, by how much and in
which direction detects it with probability ``Phi(sqrt(lambda) - z)``, ``z`` the one-sided quantile of one false
alarm per hour of walking. No detector does better (Neyman-Pearson), so the share of windows with that
probability >= 95 % bounds every monitor's.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
from scipy.stats import norm

from poecal import datasets
from poecal.estimation import evaluate
from poecal import simulate as S
from poecal.estimation import solve, streaming
from poecal.estimation.identify import is_rotation
from poecal.estimation.prior import START_STD, Groups
from poecal.estimation.residual import weights
from poecal.jobs import simulation
from poecal.geometry.robot import Robot
from poecal.estimation import monitoring
from poecal.estimation import pipeline

SIGMA = dict(sigma_trans_m=2e-4 / np.sqrt(3), sigma_rot_rad=1e-4 / np.sqrt(3))
CHANGES = [("R_AnklePitch.wz", v) for v in (0.001, 0.002, 0.005, 0.01, 0.02)] + \
          [("L_KneePitch.vz", v) for v in (0.0005, 0.001, 0.002, 0.003, 0.005, 0.01, 0.02)]
CHANGE_AT_S = 40.0
#: 3 mm / 5 mrad changes of the issue, per robot: an ankle rotation, a knee offset, a hip rotation.
VERSUS_BATCH = {"dyros_jet": [("R_AnklePitch.wz", 0.005), ("L_KneePitch.vz", 0.003), ("R_HipRoll.wx", 0.005)],
                "talos": [("leg_right_5_joint.wz", 0.005), ("leg_left_4_joint.vz", 0.003),
                          ("leg_right_2_joint.wx", 0.005)]}


def calibrated_monitor(robot: Robot, seed: int) -> tuple[np.ndarray, streaming.Monitor]:
    """The robot deformed at random (``seed``), calibrated from a 60 s walk, and its monitor (default settings,
    the calibration's posterior covariance)."""
    actual = S.random_actual(robot.model, seed)
    train = S.simulate(robot, S.Gait(duration_s=60), S.Noise.preset("paper"), seed=seed, actual=actual)
    prep = pipeline.prepare_logs(robot, train.joint_log(), train.pose_log())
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
    table = pipeline.prepare_logs(robot, walk.joint_log(), walk.pose_log()).walking.pairs
    t0 = time.perf_counter()
    _, delay, named, false_alarms, t_alarm, state = replay(mon, robot, table, CHANGE_AT_S)
    return {"seed": seed, "parameter": name, "amount": amount, "detected": delay is not None,
            "delay_phases": delay if delay is not None else np.nan, "delay_s": t_alarm - CHANGE_AT_S,
            "named_first": bool(named) and named[0] == name.rsplit(".", 1)[0],
            "false_alarms_before": false_alarms, "phases": state.phases,
            "per_phase_ms": (time.perf_counter() - t0) / state.phases * 1e3}


def replay(mon: streaming.Monitor, robot: Robot, table, change_at_s: float):
    """The walk through the monitor: (phases after the change, the first alarm after it (phases after the change,
    or None), the joints named then, false alarms before it, the first alarm's start time, the final state)."""
    state = streaming.MonitorState.start(mon)
    after, first, named, false_alarms, t_alarm = 0, None, (), 0, np.nan
    for sel, foot, qa, qb, dg in monitoring.walk_phases(table, robot):
        rep = streaming.update(mon, state, {foot: qa}, {foot: qb}, {foot: dg})
        is_after = sel.t_b_s.max() > change_at_s
        after += int(is_after)
        false_alarms += int(rep.alarm and not is_after)
        if rep.alarm and is_after and first is None:
            first, named, t_alarm = after, rep.changed_joints, float(sel.t_a_s.min())
    return after, first, named, false_alarms, t_alarm, state


def versus_batch(name: str, seed: int, parameter: str, amount: float, change_at_s: float = 60.0) -> dict:
    """The monitor's re-estimated model 60 s after a change against a batch calibration on those 60 s."""
    robot = Robot.load(datasets.robot_spec(name))
    actual, mon = calibrated_monitor(robot, seed)
    changed = simulation.changed_parameters(robot, actual, {parameter: amount})
    walk = S.simulate(robot, S.Gait(duration_s=2 * change_at_s), S.Noise.preset("paper"), seed=seed + 2000,
                      actual=actual, change=(change_at_s, changed))
    joints, poses = walk.joint_log(), walk.pose_log()
    table = pipeline.prepare_logs(robot, joints, poses).walking.pairs
    after, first, named, false_alarms, _, state = replay(mon, robot, table, change_at_s)
    keep_j, keep_p = joints.time_s >= change_at_s, poses.time_s >= change_at_s
    post = pipeline.prepare_logs(robot, replace(joints, time_s=joints.time_s[keep_j], q=joints.q[keep_j]),
                                  replace(poses, time_s=poses.time_s[keep_p],
                                          T_world_camera=poses.T_world_camera[keep_p]))
    batch = solve.fit(post.model, post.observations, solve.Settings(**SIGMA))
    held = S.simulate(robot, S.Gait(), S.Noise(), seed=seed + 3000, actual=changed)
    err = {k: float(evaluate.walk_errors(held, p)[0].mean())
           for k, p in (("monitor", state.p), ("batch", batch.params), ("before", mon.p_ref))}
    return {"robot": name, "seed": seed, "parameter": parameter, "amount": amount, "detected": first is not None,
            "delay_phases": first if first is not None else np.nan,
            "named_first": bool(named) and named[0] == parameter.rsplit(".", 1)[0],
            "false_alarms_before": false_alarms, "held_out_monitor_mm": err["monitor"],
            "held_out_batch_mm": err["batch"], "held_out_before_mm": err["before"],
            "monitor_over_batch": err["monitor"] / err["batch"]}


def detection_bound(name: str, seed: int = 1, window: int = 5, translation_m: float = 0.003,
                    rotation_rad: float = 0.005, false_alarms_per_hour: float = 1.0) -> pd.DataFrame:
    """Per parameter: the oracle's detection probability of a single change in windows of ``window`` phases of
    a 120 s walk (module docstring), its median, best and the share of windows >= 95 %."""
    robot = Robot.load(datasets.robot_spec(name))
    actual, mon = calibrated_monitor(robot, seed)
    walk = S.simulate(robot, S.Gait(duration_s=120), S.Noise.preset("paper"), seed=seed + 4000, actual=actual)
    table = pipeline.prepare_logs(robot, walk.joint_log(), walk.pose_log()).walking.pairs
    diag = []
    for _, foot, qa, qb, dg in monitoring.walk_phases(table, robot):
        _, F = streaming.phase_terms(mon, {foot: qa}, {foot: qb}, {foot: dg}, mon.p_ref)
        diag.append(np.diag(F))
    diag = np.array(diag)
    phases_per_hour = len(diag) * 3600.0 / 120.0
    z = norm.isf(1.0 / (false_alarms_per_hour * phases_per_hour))
    names = robot.model.param_names
    delta = np.where(is_rotation(names), rotation_rad, translation_m)
    sums = np.array([diag[i:i + window].sum(axis=0) for i in range(len(diag) - window + 1)])  # (windows, P)
    prob = norm.cdf(np.sqrt(delta**2 * sums) - z)
    return pd.DataFrame({"robot": name, "parameter": names, "amount": delta,
                         "median_probability": np.median(prob, axis=0), "best_probability": prob.max(axis=0),
                         "share_windows_95": (prob >= 0.95).mean(axis=0)})


def unchanged_hour(name: str, seed: int) -> dict:
    """An hour of walking of an unchanged robot replayed against its calibration: the false alarms."""
    robot = Robot.load(datasets.robot_spec(name))
    actual, mon = calibrated_monitor(robot, seed)
    walk = S.simulate(robot, S.Gait(duration_s=3600), S.Noise.preset("paper"), seed=seed + 777, actual=actual)
    table = pipeline.prepare_logs(robot, walk.joint_log(), walk.pose_log()).walking.pairs
    state = streaming.MonitorState.start(mon)
    alarms, ratios = 0, []
    t0 = time.perf_counter()
    for _, foot, qa, qb, dg in monitoring.walk_phases(table, robot):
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
    ap.add_argument("--versus-batch", nargs="+", metavar="ROBOT", default=None,
                    help="instead: the monitor after a 3 mm / 5 mrad change against a batch calibration")
    ap.add_argument("--bound", nargs="+", metavar="ROBOT", default=None,
                    help="instead: the best detection probability any test has within five phases")
    ap.add_argument("--out", default="results/monitor_detection")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pd.set_option("display.width", 160)
    pd.set_option("display.precision", 3)
    if args.bound:
        df = pd.concat([detection_bound(name) for name in args.bound])
        df.to_parquet(out / "detection_bound.parquet")
        summary = df.groupby("robot").agg(parameters=("parameter", "size"),
                                          any_window_95=("best_probability", lambda p: int((p >= 0.95).sum())),
                                          median_window_95=("median_probability", lambda p: int((p >= 0.95).sum())),
                                          best_probability=("best_probability", "max"),
                                          median_probability=("median_probability", "median"))
        print(summary.reset_index().to_string(index=False))
        print(df.sort_values("best_probability", ascending=False).groupby("robot").head(5).to_string(index=False))
        print(f"wrote {out}/detection_bound.parquet")
        return 0
    if args.versus_batch:
        rows = []
        for name in args.versus_batch:
            for parameter, amount in VERSUS_BATCH[name]:
                for seed in range(1, args.seeds + 1):
                    rows.append(versus_batch(name, seed, parameter, amount))
                    print(rows[-1], flush=True)
        df = pd.DataFrame(rows)
        df.to_parquet(out / "versus_batch.parquet")
        table = df.groupby(["robot", "parameter", "amount"]).agg(
            detected=("detected", "mean"), within_5=("delay_phases", lambda d: float((d <= 5).mean())),
            delay_phases=("delay_phases", "median"), named_first=("named_first", "mean"),
            monitor_mm=("held_out_monitor_mm", "mean"), batch_mm=("held_out_batch_mm", "mean"),
            before_mm=("held_out_before_mm", "mean"), monitor_over_batch=("monitor_over_batch", "max"))
        print(table.reset_index().to_string(index=False))
        print(f"wrote {out}/versus_batch.parquet")
        return 0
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
    print(table.reset_index().to_string(index=False))
    print(f"wrote {out}/monitor_detection.parquet in {time.perf_counter() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
