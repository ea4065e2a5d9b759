"""The ``poecal calibrate-tracker`` job: a fixed-base chain (an arm; on a humanoid, camera -> hand) calibrated
from postures measured by a tracker (:func:`poecal.estimation.tracker_fit.calibrate_tracker`), written as a
result folder (:func:`poecal.outputs.tracker_result.write_results`).
"""

from __future__ import annotations

import os
import time
from typing import Callable

from ..estimation import solve
from ..estimation.tracker_fit import TrackerInputs, calibrate_tracker
from ..outputs import results, tracker_result

__all__ = ["run"]


def run(inputs: TrackerInputs, settings: solve.Settings, out: str | os.PathLike,
        progress: Callable[[str], None] | None = None, report: bool = True, accept_misfit: bool = False) -> dict:
    """Load, check, calibrate, cross-validate and write the result folder (all-or-nothing); returns the
    summary."""
    t0 = time.perf_counter()
    say = progress or (lambda _m: None)
    results.check_destination(out, [inputs.urdf, inputs.measurements], "tracker")
    cal = calibrate_tracker(inputs, settings, say, accept_misfit)
    say("writing the result")
    return tracker_result.write_results(out, inputs, cal, settings, t0, report)
