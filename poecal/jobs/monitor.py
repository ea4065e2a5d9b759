"""The ``poecal monitor`` job: replay a walk against a calibrated result, one single-support phase at a time, as
the robot would on board (:mod:`poecal.streaming`): a consistency test per phase, the joints named on an alarm,
and the model re-estimated after it.

Writes ``monitor.parquet`` (one row per phase: ``t_start_s``, ``t_end_s``, ``foot``, ``pairs``, ``statistic``,
``threshold``, ``dof``, ``window``, ``alarm``, ``changed_joints``, ``change_mm``), ``recalibrated.urdf`` (the model
re-estimated after the last alarm, the input model when none), ``monitor.json`` and ``monitor.png``.
"""

from __future__ import annotations

import json
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np

from .. import files
from ..errors import InputError
from ..estimation import evaluate, residual, streaming
from ..estimation.prior import START_STD, Groups
from ..estimation.residual import weights
from ..geometry import urdf
from ..geometry.robot import Robot
from ..outputs import results
from ..walking import pairs as pairs_mod
from . import validate
from .validate import WalkSource

TABLE = "monitor.parquet"
RECALIBRATED_URDF = "recalibrated.urdf"


#: The longest test window [single-support phases]: some hours of walking; the ring of per-phase information
#: (8 P^2 bytes a phase, 65 kB for 90 parameters) stays within a few hundred MB, in Python and in the C state.
MAX_WINDOW_PHASES = 5000


@dataclass(frozen=True)
class MonitorOptions:
    false_alarm: float = 1e-4  # per single-support phase
    windows: tuple[int, ...] = (5, 20, 80)
    change_std: tuple[float, float] = START_STD  # the re-estimation's prior on a change (m, rad)
    forgetting: float = 1.0

    def __post_init__(self):
        if not (0 < self.false_alarm < 1):
            raise InputError(f"--false-alarm {self.false_alarm}: give a probability between 0 and 1, e.g. 1e-4")
        if not self.windows or min(self.windows) < 1:
            raise InputError(f"--windows {self.windows}: give phase counts of at least 1, e.g. 5 20 80")
        if max(self.windows) > MAX_WINDOW_PHASES:
            raise InputError(f"--windows {max(self.windows)}: the monitor keeps every phase of its longest window "
                             f"(its information, P x P numbers each); give at most {MAX_WINDOW_PHASES} phases, e.g. "
                             "5 20 80")
        if not (0 < self.forgetting <= 1):
            raise InputError(f"--forgetting {self.forgetting}: give a factor in (0, 1]")


def monitor_of(res: results.ResultFolder, robot: Robot, options: MonitorOptions) -> streaming.Monitor:
    """The constant model of the monitor from a calibration result: its calibrated parameters, the noise it was
    calibrated at, and their posterior covariance, rebuilt from the result's own pairs and prior (the
    correlations matter: a combination the walk determined well is not uncertain because its terms are)."""
    summ = res.summary
    settings = summ.get("settings") or {}
    try:
        sig_rot, sig_trans = float(settings["sigma_rot_rad"]), float(settings["sigma_trans_m"])
    except (KeyError, TypeError, ValueError):
        raise InputError(f"{res.folder / results.SUMMARY}: no noise settings; run the calibration again") from None
    scale = float(summ.get("sigma_scale") or 1.0)
    model = robot.model
    names = model.param_names
    w = weights(sig_rot, sig_trans) / scale
    component = Groups.make("component", names)
    change_std = component.expand(component.of(*options.change_std))
    estimator = summ.get("estimator") or {}
    if estimator.get("prior_std"):
        groups = Groups.make(estimator.get("prior_groups") or "tied", names)
        prior = groups.expand([estimator["prior_std"][g] for g in groups.names])
    else:  # a truncated fit: no prior of its own
        prior = change_std
    table = pairs_mod.PairTable.from_columns(res.columns("pairs"), str(res.folder / "pairs.parquet"))
    robust = res.columns("pairs").get("robust_weight")
    pair_w = table.weights((summ.get("pair_options") or {}).get("odometry", "increment"))
    if robust is not None:
        pair_w = pair_w * np.asarray(robust, float)
    P = model.n_params
    F = np.zeros((P, P))
    for foot, chain in model.chains.items():
        rows = table.foot == foot
        if not rows.any():
            continue
        qa, qb, dg = table.select(rows).arrays(chain.joint_names)
        _, J = residual.relative_residuals(chain, qa, qb, dg, model.nominal)
        Jw = J * w[None, :, None] * np.sqrt(pair_w[rows])[:, None, None]
        F += np.einsum("nki,nkj->ij", Jw, Jw)
    covariance = np.linalg.inv(F + np.diag(1.0 / prior**2))
    scale = float((summ.get("pair_options") or {}).get("odometry_scale", 1.0))
    return streaming.Monitor(model, model.nominal.copy(), covariance, w, change_std, options.false_alarm,
                             tuple(options.windows), forgetting=options.forgetting, odometry_scale=scale)


def phases(table: pairs_mod.PairTable) -> list[np.ndarray]:
    """The rows of each single-support phase, in time order."""
    keys = {}
    for i, key in enumerate(zip(table.foot, table.phase)):
        keys.setdefault(key, []).append(i)
    return sorted((np.array(v) for v in keys.values()), key=lambda rows: table.t_a_s[rows].min())


def walk_phases(table: pairs_mod.PairTable, robot: Robot):
    """``(rows, foot, q_a, q_b, dg)`` of each single-support phase of a pair table, in time order: what the
    monitor consumes (the C monitor the same, pair by pair)."""
    for idx in phases(table):
        sel = table.select(idx)
        foot = str(sel.foot[0])
        qa, qb, dg = sel.arrays(robot.model.chains[foot].joint_names)
        yield sel, foot, qa, qb, dg


def check_reestimate(mon: streaming.Monitor, p: np.ndarray, since_alarm) -> str | None:
    """Why the model re-estimated after an alarm is not to be trusted (the misfit checks of a calibration, on the
    phases since the first alarm: residuals far above the noise, or a joint origin moved implausibly far), or
    None. A walk no kinematic change explains (a VO that lost its translation, a wrong input) then keeps the
    last good model instead of bending the robot to fit it."""
    scale = streaming.noise_scale(mon, [(foot, qa, qb, dg) for _, foot, qa, qb, dg in since_alarm], p)
    change = evaluate.largest_change_m(mon.p_ref, p)
    if scale <= evaluate.MISFIT_SCALE and change <= evaluate.MAX_CHANGE_M:
        return None
    what = (f"its residuals stay {scale:.3g}x the calibration's noise" if scale > evaluate.MISFIT_SCALE else
            f"it moves a joint origin by {change * 1e3:.0f} mm(-equivalent), far beyond a knocked robot")
    return (f"the walk changed after the alarm, but no kinematic change explains it: re-estimated, {what}; "
            "recalibrated.urdf keeps the result's model: check the odometry (lost tracking, frozen poses) and the "
            "logs, then calibrate again")


def run(result: str | Path, walk: WalkSource, out: str | Path, options: MonitorOptions = MonitorOptions(),
        progress: Callable[[str], None] | None = None) -> dict:
    say = progress or (lambda _m: None)
    t0 = time.perf_counter()
    res = results.read(result)
    if not res.has("pairs"):
        raise InputError(f"{res.folder}: not a walking calibration (no pairs table); poecal monitor replays walks "
                         "against a poecal calibrate or poecal demo result")
    inputs_paths = [p for p in (walk.joints, walk.poses) if p is not None]
    results.check_destination(out, inputs_paths + [res.folder], "monitor")
    robot = Robot.load(res.robot_spec("calibrated"))
    prep, source = validate.read_walk(res, walk, robot, "calibrated", say)
    mon = monitor_of(res, robot, options)
    state = streaming.MonitorState.start(mon)
    table = prep.walking.pairs
    rows = {k: [] for k in ("t_start_s", "t_end_s", "foot", "pairs", "statistic", "threshold", "dof", "window",
                            "alarm", "changed_joints", "change_mm")}
    walked = list(walk_phases(table, robot))
    say(f"replaying {len(walked)} single-support phases (false alarm {options.false_alarm:g} per phase, windows "
        f"{', '.join(map(str, options.windows))} phases)")
    t_mon = time.perf_counter()
    alarms = []
    for sel, foot, qa, qb, dg in walked:
        rep = streaming.update(mon, state, {foot: qa}, {foot: qb}, {foot: dg})
        for k, v in (("t_start_s", float(sel.t_a_s.min())), ("t_end_s", float(sel.t_b_s.max())), ("foot", foot),
                     ("pairs", len(sel)), ("statistic", rep.statistic), ("threshold", rep.threshold),
                     ("dof", rep.dof), ("window", rep.window), ("alarm", rep.alarm),
                     ("changed_joints", ",".join(rep.changed_joints)),
                     ("change_mm", float(max(rep.change.values())) if rep.change else 0.0)):
            rows[k].append(v)
        if rep.alarm:
            alarms.append({"t_s": rows["t_start_s"][-1], "joints": list(rep.changed_joints), "change_mm": rep.change,
                           "statistic": rep.statistic, "threshold": rep.threshold, "window": rep.window})
            say(f"alarm at t = {rows['t_start_s'][-1]:.1f} s: statistic {rep.statistic:.1f} > {rep.threshold:.1f} "
                f"({rep.dof} directions, {rep.window} phases); changed: {', '.join(rep.changed_joints) or 'no single joint'}")
    per_phase_ms = (time.perf_counter() - t_mon) / max(len(walked), 1) * 1e3
    columns = {k: np.array(v) for k, v in rows.items()}
    refused = check_reestimate(mon, state.p, [w for w in walked if w[0].t_a_s.min() >= alarms[0]["t_s"]]) \
        if alarms else None
    summary = {"kind": "monitor", "result": str(res.folder), "source": source, "phases": len(walked),
               "alarms": alarms, "options": asdict(options), "recalibrated": bool(alarms) and refused is None,
               "refused": refused, "per_phase_ms": per_phase_ms, "wall_time_s": time.perf_counter() - t0}
    from ..outputs import report

    with results.writing(out, "monitor", inputs_paths) as w:
        files.write_table(w.path(TABLE), columns)
        text = urdf.export_text(robot.model, state.p) if summary["recalibrated"] else robot.description.text
        w.text(RECALIBRATED_URDF, text)
        w.text("monitor.json", json.dumps(summary, indent=1, default=results.json_default))
        for name in report.monitor_figure(w.folder, columns, alarms):
            w.path(name)
    return summary
