"""The on-board monitor of a walking calibration (:mod:`poecal.estimation.streaming`) built from the pairs it was
calibrated on, the phases of a walk as the monitor consumes them, and the check that keeps a re-estimate no
kinematic change explains from replacing the model.
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from typing import Callable

import numpy as np

from ..errors import InputError
from ..geometry.chain import Model
from ..geometry.robot import Robot
from ..walking import pairs as pairs_mod
from . import evaluate, residual, streaming
from .prior import START_STD

__all__ = ["MAX_WINDOW_PHASES", "MonitorOptions", "posterior_monitor", "phases", "walk_phases", "check_reestimate",
           "Alarm", "Replay", "MonitorSummary", "replay"]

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


def posterior_monitor(model: Model, table: pairs_mod.PairTable, pair_weights: np.ndarray, w: np.ndarray,
                      prior_std: np.ndarray, change_std: np.ndarray, options: MonitorOptions,
                      odometry_scale: float = 1.0) -> streaming.Monitor:
    """The monitor of the calibrated ``model`` (its nominal: the calibrated parameters) with their posterior
    covariance, rebuilt from the pairs it was calibrated on (``table``, weighted by ``pair_weights``), the
    residual weights ``w`` (1/noise) and the calibration's prior std (the correlations matter: a combination the
    walk determined well is not uncertain because its terms are)."""
    P = model.n_params
    F = np.zeros((P, P))
    for foot, chain in model.chains.items():
        rows = table.foot == foot
        if not rows.any():
            continue
        qa, qb, dg = table.select(rows).arrays(chain.joint_names)
        _, J = residual.relative_residuals(chain, qa, qb, dg, model.nominal)
        Jw = J * w[None, :, None] * np.sqrt(pair_weights[rows])[:, None, None]
        F += np.einsum("nki,nkj->ij", Jw, Jw)
    covariance = np.linalg.inv(F + np.diag(1.0 / prior_std**2))
    return streaming.Monitor(model, model.nominal.copy(), covariance, w, change_std, options.false_alarm,
                             tuple(options.windows), forgetting=options.forgetting, odometry_scale=odometry_scale)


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


@dataclass(frozen=True)
class Alarm:
    """An alarm of the monitor: when, the joints named, their estimated change (mm-equivalent), the test."""

    t_s: float
    joints: tuple[str, ...]
    change_mm: dict[str, float]
    statistic: float
    threshold: float
    window: int
    change_rot_mrad: dict[str, float] = field(default_factory=dict)  # per joint, the rotation of its change
    change_trans_mm: dict[str, float] = field(default_factory=dict)  # and its translation

    def to_json(self) -> dict:
        return {**asdict(self), "joints": list(self.joints)}

    def describe(self) -> str:
        """The joints named, each with the change of its origin the alarm's window saw (a part of a knock, the
        re-estimate that follows finds the rest) as a rotation and a translation."""
        seen = ", ".join(f"{j} {self.change_rot_mrad.get(j, 0.0):.3g} mrad / {self.change_trans_mm.get(j, 0.0):.3g} mm"
                         for j in self.joints)
        return f"{', '.join(self.joints)} (seen so far: {seen})" if self.joints else "no single joint named"


#: The per-phase columns of a replay (``monitor.parquet``).
REPLAY_COLUMNS = ("t_start_s", "t_end_s", "foot", "pairs", "statistic", "threshold", "dof", "window", "alarm",
                  "changed_joints", "change_mm")


@dataclass(frozen=True, eq=False)
class Replay:
    """A walk replayed against a monitor: one row per single-support phase (:data:`REPLAY_COLUMNS`), the alarms,
    the model the monitor trusts at the end and why a re-estimate was refused (None: accepted, or no alarm)."""

    columns: dict
    alarms: tuple[Alarm, ...]
    p: np.ndarray
    refused: str | None
    phases: int
    per_phase_ms: float

    @property
    def recalibrated(self) -> bool:
        return bool(self.alarms) and self.refused is None


def replay(mon: streaming.Monitor, walked: list, progress: Callable[[str], None] | None = None) -> Replay:
    """Replay the phases ``walked`` (:func:`walk_phases`) one at a time, as the robot would on board; after an
    alarm, the re-estimate must pass :func:`check_reestimate`."""
    say = progress or (lambda _m: None)
    state = streaming.MonitorState.start(mon)
    rows = {k: [] for k in REPLAY_COLUMNS}
    alarms = []
    t0 = time.perf_counter()
    for sel, foot, qa, qb, dg in walked:
        rep = streaming.update(mon, state, {foot: qa}, {foot: qb}, {foot: dg})
        for k, v in (("t_start_s", float(sel.t_a_s.min())), ("t_end_s", float(sel.t_b_s.max())), ("foot", foot),
                     ("pairs", len(sel)), ("statistic", rep.statistic), ("threshold", rep.threshold),
                     ("dof", rep.dof), ("window", rep.window), ("alarm", rep.alarm),
                     ("changed_joints", ",".join(rep.changed_joints)),
                     ("change_mm", float(max(rep.change.values())) if rep.change else 0.0)):
            rows[k].append(v)
        if rep.alarm:
            alarms.append(Alarm(rows["t_start_s"][-1], tuple(rep.changed_joints), rep.change, rep.statistic,
                                rep.threshold, rep.window, {j: r for j, (r, _) in rep.change_parts.items()},
                                {j: t for j, (_, t) in rep.change_parts.items()}))
            say(f"alarm at t = {rows['t_start_s'][-1]:.1f} s: statistic {rep.statistic:.1f} > {rep.threshold:.1f} "
                f"({rep.dof} directions, {rep.window} phases); changed: {', '.join(rep.changed_joints) or 'no single joint'}")
    per_phase_ms = (time.perf_counter() - t0) / max(len(walked), 1) * 1e3
    refused = check_reestimate(mon, state.p, [w for w in walked if w[0].t_a_s.min() >= alarms[0].t_s]) \
        if alarms else None
    return Replay({k: np.array(v) for k, v in rows.items()}, tuple(alarms), state.p.copy(), refused, len(walked),
                  per_phase_ms)


@dataclass(frozen=True)
class MonitorSummary:
    """What ``poecal monitor`` did (``monitor.json``)."""

    result: str
    source: dict
    phases: int
    alarms: tuple[Alarm, ...]
    options: MonitorOptions
    recalibrated: bool
    refused: str | None
    per_phase_ms: float
    wall_time_s: float = field(default=0.0)

    def to_json(self) -> dict:
        return {"kind": "monitor", "result": self.result, "source": self.source, "phases": self.phases,
                "alarms": [a.to_json() for a in self.alarms], "options": asdict(self.options),
                "recalibrated": self.recalibrated, "refused": self.refused, "per_phase_ms": self.per_phase_ms,
                "wall_time_s": self.wall_time_s}
