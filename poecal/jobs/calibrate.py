"""The ``poecal calibrate`` job: a URDF and walking logs in, a calibrated URDF and result tables out.

The calibration is :func:`poecal.estimation.calibration.calibrate`; everything is computed before anything is
written, and the result folder is replaced as a whole (:func:`poecal.outputs.tables.write_results`).
"""

from __future__ import annotations

import os
import time
from typing import Callable

from ..estimation import calibration, solve
from ..estimation.pipeline import Inputs
from ..outputs import results, tables
from ..outputs.summary import WalkingSummary

__all__ = ["run"]


def run(inputs: Inputs, settings: solve.Settings, out: str | os.PathLike,
        progress: Callable[[str], None] | None = None, report: bool = True,
        accept_misfit: bool = False) -> WalkingSummary:
    """Prepare, solve and write; returns the summary."""
    t0 = time.perf_counter()
    say = progress or (lambda _msg: None)
    results.check_destination(out, inputs.files(), "walking")
    cal = calibration.calibrate(inputs, settings, say, accept_misfit)
    remaining = cal.remaining()
    if remaining is not None:
        say("what is left: " + remaining.describe())
    say("writing the result")
    return tables.write_results(out, cal.prepared, cal.result, cal.settings or settings, t0, clock=cal.clock,
                                report=report,
                                extra_summary={"misfit": cal.misfit, "clock_hint": cal.clock_hint,
                                               "odometry_scale": cal.scale_summary(),
                                               "odometry_frame": cal.odometry_frame.to_json()
                                               if cal.odometry_frame is not None else {"applied": False,
                                                                                       "mode": "urdf"},
                                               "noise_shape": cal.noise_summary(),
                                               "sole_motion": cal.sole_summary(),
                                               "compliance": cal.compliance_summary(),
                                               "contact": cal.contact_summary(),
                                               "remaining": remaining.to_json() if remaining else None,
                                               "timings_s": cal.timings_s})
