"""The tables and the summary of a calibration result, and the result folder of a walking calibration.

:func:`parameter_table`, :func:`directions_table` and :func:`fit_summary` are shared by walking and tracker
results; :func:`write_results` writes a walking calibration's folder as a whole (:mod:`poecal.outputs.results`).
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..estimation import solve
from ..estimation.pipeline import Prepared, pair_errors
from ..geometry import urdf
from ..geometry.chain import COMPONENT_UNITS, COMPONENTS, Model
from . import results
from .summary import FitSummary, WalkingSummary

__all__ = ["parameter_table", "directions_table", "pairs_table", "singular_values_table", "fit_summary", "summary",
           "write_results", "finish"]

def parameter_table(model: Model, result: solve.Result, actual: np.ndarray | None = None) -> dict:
    cols = {
        "name": np.array(model.param_names),
        "joint": np.repeat(np.array(model.blocks), 6),
        "component": np.array(list(COMPONENTS) * len(model.blocks)),
        "unit": np.array(list(COMPONENT_UNITS) * len(model.blocks)),
        "nominal": model.nominal,
        "calibrated": result.params,
        "std": result.std,
        "identifiable": result.identifiability.identifiable.astype(bool),
    }
    if actual is not None:
        cols["actual"] = np.asarray(actual, float)
    return cols


def directions_table(directions: list[dict]) -> dict:
    """The determined combinations as a table: label, lead parameter, estimate, std, prior std, actual (mm-eq)
    and the terms (JSON)."""
    keys = ("direction", "label", "lead", "estimate_mm", "std_mm", "prior_std_mm", "actual_mm")
    cols = {k: np.array([d[k] for d in directions]) for k in keys}
    cols["terms"] = np.array([json.dumps(d["terms"]) for d in directions])
    return cols


def pairs_table(prep: Prepared, result: solve.Result) -> dict:
    t = prep.walking.pairs
    cols = t.columns()
    for label, p in (("nominal", prep.model.nominal), ("calibrated", result.params)):
        cols[f"err_pos_mm_{label}"], cols[f"err_rot_mrad_{label}"] = pair_errors(prep, p)
    w = np.ones(len(t))
    for foot, rw in result.pair_weights.items():
        w[t.foot == foot] = rw
    cols["robust_weight"] = w
    return cols


def _rms(x) -> float:
    x = np.asarray(x)
    return float(np.sqrt(np.mean(x**2))) if x.size else float("nan")


def fit_summary(model: Model, result: solve.Result, settings: solve.Settings) -> dict:
    """What the fit decided (:class:`poecal.outputs.summary.FitSummary`), as ``summary.json`` holds it."""
    return FitSummary.of(model, result, settings).to_json()


def summary(prep: Prepared, result: solve.Result, pairs_cols: dict, settings: solve.Settings) -> WalkingSummary:
    """The summary of a walking calibration (the robot, inputs and clock filled in by :func:`write_results`)."""
    moved = pairs_cols["frame_a"] != pairs_cols["frame_b"]  # not an anchored phase's first frame with itself
    return WalkingSummary(prep.walking.summary["pairs"], prep.walking.summary, prep.options,
                          FitSummary.of(prep.model, result, settings),
                          _rms(pairs_cols["err_pos_mm_nominal"][moved]), _rms(pairs_cols["err_pos_mm_calibrated"][moved]),
                          _rms(pairs_cols["err_rot_mrad_nominal"][moved]),
                          _rms(pairs_cols["err_rot_mrad_calibrated"][moved]))


def write_results(out: str | os.PathLike, prep: Prepared, result: solve.Result, settings: solve.Settings,
                  t_start: float, actual: np.ndarray | None = None, extra_summary: dict | None = None,
                  clock=None, extra_files: Callable[[Path], list[str]] | None = None, report: bool = True,
                  evaluation: dict | None = None) -> WalkingSummary:
    """Write the result folder of a walking calibration (all-or-nothing); returns the summary.

    ``extra_files(staging_folder)`` may write more files into the result and return their names."""
    pdf = pairs_table(prep, result)
    spec = prep.robot.spec
    summ = replace(summary(prep, result, pdf, settings),
                   robot={**spec.to_json(), "urdf": results.NOMINAL_URDF, "source_urdf": str(spec.urdf),
                          "actual_parameters": None},
                   inputs=prep.inputs.to_json() if prep.inputs is not None else None,
                   clock_offset={"offset_s": prep.options.clock_offset_s, "estimated": clock is not None,
                                 "std_s": clock.std_s if clock is not None else None},
                   extra=dict(extra_summary or {}))
    directions = result.directions(prep.model.nominal, actual)
    inputs = prep.inputs.files() if prep.inputs is not None else []
    with results.writing(out, "walking", inputs) as w:
        if extra_files is not None:
            for name in extra_files(w.folder):
                w.path(name)
        w.table("parameters", parameter_table(prep.model, result, actual))
        w.table("pairs", pdf)
        w.table("history", result.history)
        w.table("frames", prep.walking.frames)
        w.table("singular_values", singular_values_table(result))
        w.table("directions", directions_table(directions))
        if evaluation is not None:
            w.table("evaluation", evaluation)
        if clock is not None:
            w.table("clock_offset", clock.profile)
        wall = finish(w, prep.robot.description.text, prep.model, result.params, summ.to_json(), t_start, report)
    return replace(summ, wall_time_s=wall)


def singular_values_table(result: solve.Result) -> dict:
    """The spectrum of the scaled Jacobian: ``index``, ``singular_value``."""
    sv = result.identifiability.singular_values
    return {"index": np.arange(sv.size), "singular_value": sv}


def finish(w: results.Writer, nominal_urdf_text: str, model: Model, params: np.ndarray, summ: dict, t_start: float,
           report: bool) -> float:
    """What every calibration result ends with: the nominal and calibrated URDFs, the summary (with the whole
    run's time, returned) and, with ``report``, the report and its figures."""
    w.text(results.NOMINAL_URDF, nominal_urdf_text)
    w.text(results.CALIBRATED_URDF, urdf.export_text(model, params))
    summ["wall_time_s"] = time.perf_counter() - t_start
    w.json(results.SUMMARY, summ)
    if report:
        from . import report as report_mod

        w.derived += report_mod.render_into(w.folder, summ)
    return summ["wall_time_s"]
