"""The ``poecal monitor`` job: replay a walk against a calibrated result, one single-support phase at a time, as
the robot would on board (:mod:`poecal.estimation.streaming`): a consistency test per phase, the joints named on an alarm,
and the model re-estimated after it.

Writes ``monitor.parquet`` (one row per phase: ``t_start_s``, ``t_end_s``, ``foot``, ``pairs``, ``statistic``,
``threshold``, ``dof``, ``window``, ``alarm``, ``changed_joints``, ``change_mm``), ``recalibrated.urdf`` (the model
re-estimated after the last alarm, the input model when none), ``monitor.json`` and ``monitor.png``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Callable


from .. import files
from ..errors import InputError
from ..estimation.monitoring import MonitorOptions, MonitorSummary, replay, walk_phases
from ..estimation.pipeline import WalkSource
from ..geometry import urdf
from ..geometry.robot import Robot
from ..outputs import results, stored

__all__ = ["TABLE", "RECALIBRATED_URDF", "run"]

TABLE = "monitor.parquet"
RECALIBRATED_URDF = "recalibrated.urdf"


def run(result: str | Path, walk: WalkSource, out: str | Path, options: MonitorOptions = MonitorOptions(),
        progress: Callable[[str], None] | None = None) -> MonitorSummary:
    """Replay ``walk`` against the result folder ``result`` and write the monitor folder ``out``."""
    say = progress or (lambda _m: None)
    t0 = time.perf_counter()
    res = results.read(result)
    if not res.has("pairs"):
        raise InputError(f"{res.folder}: not a walking calibration (no pairs table); poecal monitor replays walks "
                         "against a poecal calibrate or poecal demo result")
    inputs_paths = [p for p in (walk.joints, walk.poses) if p is not None]
    results.check_destination(out, inputs_paths + [res.folder], "monitor")
    robot = Robot.load(res.robot_spec("calibrated"))
    prep, source = stored.read_walk(res, walk, robot, "calibrated", say)
    mon = stored.monitor_of(res, robot, options)
    walked = list(walk_phases(prep.walking.pairs, robot))
    say(f"replaying {len(walked)} single-support phases (false alarm {options.false_alarm:g} per phase, windows "
        f"{', '.join(map(str, options.windows))} phases)")
    rep = replay(mon, walked, say)
    from ..outputs import report

    with results.writing(out, "monitor", inputs_paths) as w:
        files.write_table(w.path(TABLE), rep.columns)
        w.text(RECALIBRATED_URDF, urdf.export_text(robot.model, rep.p) if rep.recalibrated else robot.description.text)
        alarms = [a.to_json() for a in rep.alarms]
        for name in report.monitor_figure(w.folder, rep.columns, alarms):
            w.path(name)
        summary = MonitorSummary(str(res.folder), source, rep.phases, rep.alarms, options, rep.recalibrated,
                                 rep.refused, rep.per_phase_ms, time.perf_counter() - t0)
        w.text("monitor.json", json.dumps(summary.to_json(), indent=1, default=results.json_default))
    return summary
