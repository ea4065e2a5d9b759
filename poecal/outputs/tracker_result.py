"""The result folder of a tracker calibration: the tables of a calibration result (parameters, directions,
history, spectrum), ``measurements.parquet`` (per posture: the residual before and after, its held-out error in
cross-validation, the robust weight), ``frames_fitted.parquet`` (the tracker frame and marker body fitted with
the calibrated chain and with the nominal one: the baseline ``poecal validate`` compares with), the summary with
its verdict, and the report.
"""

from __future__ import annotations

import os
from dataclasses import asdict
from pathlib import Path

import numpy as np

from ..estimation import evaluate, solve, tracking
from ..estimation.tracker_fit import (TrackerCalibration, TrackerInputs, chain_result, frames_table,
                                      rotation_errors)
from . import results
from .tables import directions_table, finish, fit_summary, parameter_table, singular_values_table

__all__ = ["tracker_summary", "tracker_verdict", "write_results"]


def tracker_summary(inputs: TrackerInputs, cal: TrackerCalibration, settings: solve.Settings) -> dict:
    """The summary of a tracker result: the fit, the cross-validation, the worst postures, the compliance, the
    robot and the inputs, and the verdict (:func:`tracker_verdict`)."""
    setup, result, prob, cv = cal.setup, cal.result, cal.problem, cal.cross_validation
    train_cal, train_nom, compliant, comp = cal.train_calibrated_mm, cal.train_nominal_mm, cal.compliant, cal.compliance
    choice = cal.choice
    meas = setup.measurements
    chain = chain_result(result, prob)
    summ = {"kind": "tracker", "postures": meas.count,
            "measured": "points" if meas.points is not None else "pose",
            "points": list(meas.point_ids), "notes": list(meas.notes)}
    summ.update(fit_summary(setup.model, chain, settings))
    summ["estimator"]["noise_scale"] = result.sigma_scale
    summ["estimator"]["frames_prior_std"] = tracking.FLAT_STD

    def rms(x):
        return float(np.sqrt(np.mean(np.asarray(x) ** 2)))

    def stats(key):
        return {f"{label}_{stat}": f(cv[f"{key}_{label}"]) for label in ("nominal", "calibrated")
                for stat, f in (("mean", lambda x: float(np.mean(x))), ("rms", rms), ("max", lambda x: float(np.max(x))))}

    held = cv["heldout_mm_calibrated"].mean(1)
    worst = np.argsort(-held)[:5]
    cross = {"folds": inputs.folds, "seed": 0, "heldout_pos_mm": stats("heldout_mm"), "pairs_pos_mm": stats("pairs_mm")}
    if meas.poses is not None:
        cross["heldout_rot_mrad"] = stats("heldout_mrad")
    summ.update({
        "rms_err_pos_mm_before": rms(train_nom), "rms_err_pos_mm_after": rms(train_cal),
        "cross_validation": cross,
        "worst_postures": [{"row": int(meas.rows[k]), "train_mm": float(train_cal[k].mean()),
                            "heldout_mm": float(held[k]), "robust_weight": float(result.pair_weights["arm"][k])}
                           for k in worst],
        "compliance": {"mode": inputs.compliance, "joints": list(compliant),
                       "values_rad_per_Nm": comp,
                       "cross_validated_mm": choice.cross_validated_mm if choice else None,
                       "screened_mm": choice.screened_mm if choice else None,
                       "note": "not in calibrated.urdf (a URDF has no compliance); apply q + c * tau(q)"
                       if compliant else None},
        "robot": {"urdf": results.NOMINAL_URDF, "source_urdf": str(inputs.urdf), "base": inputs.base,
                  "tool": inputs.tool, "freeze": dict(inputs.freeze), "gravity": list(inputs.gravity)},
        "inputs": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(inputs).items()},
        "data": {"source": {"measurements": str(inputs.measurements)}},
    })
    h, p = cross["heldout_pos_mm"], cross["pairs_pos_mm"]
    summ["evaluation"] = {
        "held-out postures (cross-validation)": {"nominal_mm": h["nominal_mean"], "calibrated_mm": h["calibrated_mean"]},
        "held-out pairs, tracker-frame-free": {"nominal_mm": p["nominal_mean"], "calibrated_mm": p["calibrated_mean"]}}
    summ["verdict"] = tracker_verdict(summ)
    return summ


def tracker_verdict(summ: dict) -> str:
    """What cross-validation says of the calibration, in plain words, including what it cannot support."""
    cv = summ["cross_validation"]
    h, p = cv["heldout_pos_mm"], cv["pairs_pos_mm"]
    gain = 1 - h["calibrated_mean"] / h["nominal_mean"]
    parts = []
    if h["calibrated_mean"] < h["nominal_mean"] and p["calibrated_mean"] <= p["nominal_mean"]:
        parts.append(f"On postures it did not see, the calibrated chain predicts the marker {gain:.0%} better than the "
                     f"nominal one ({h['nominal_mean']:.3g} -> {h['calibrated_mean']:.3g} mm mean, {cv['folds']}-fold "
                     f"cross-validation), and the tracker-frame-free pair check agrees ({p['nominal_mean']:.3g} -> "
                     f"{p['calibrated_mean']:.3g} mm).")
    else:
        parts.append(f"Cross-validation does not support this calibration: held-out postures {h['nominal_mean']:.3g} "
                     f"-> {h['calibrated_mean']:.3g} mm mean, the tracker-frame-free pair check "
                     f"{p['nominal_mean']:.3g} -> {p['calibrated_mean']:.3g} mm; keep the nominal URDF, or record "
                     "more postures.")
    parts.append(f"The data determine {summ['rank']} of the {summ['parameters']} joint-origin directions; the prior "
                 "holds the rest.")
    worst = summ["worst_postures"][0] if summ["worst_postures"] else None
    if worst and worst["heldout_mm"] > 3 * h["calibrated_mean"]:
        parts.append(f"Row {worst['row']} is off by {worst['heldout_mm']:.3g} mm held out, "
                     f"{worst['heldout_mm'] / h['calibrated_mean']:.2g}x the mean: check that posture.")
    if summ["rms_err_pos_mm_after"] > 0 and summ["estimator"]["noise_scale"] > evaluate.MISFIT_SCALE:
        parts.append(f"The training fit stays {summ['estimator']['noise_scale']:.2g}x above the stated noise: "
                     "something the geometry does not model remains (bending, backlash).")
    comp = summ["compliance"]
    if comp["mode"] == "auto":
        parts.append(f"Compliance kept for {', '.join(comp['joints']) or 'no joint'} by cross-validation on the same "
                     "folds (the held-out figure is then slightly optimistic).")
    return " ".join(parts)


def write_results(out: str | os.PathLike, inputs: TrackerInputs, cal: TrackerCalibration, settings: solve.Settings,
                  t0: float, report: bool = True) -> dict:
    """Write the result folder of a tracker calibration (all-or-nothing); returns the summary."""
    setup, result, meas, cv = cal.setup, cal.result, cal.setup.measurements, cal.cross_validation
    train_cal, train_nom, pred, pred0 = cal.train_calibrated_mm, cal.train_nominal_mm, cal.predicted, cal.predicted_nominal
    summ = tracker_summary(inputs, cal, settings)
    summ["misfit"] = cal.misfit
    chain = chain_result(result, cal.problem)
    meas_cols = {"row": meas.rows.astype(np.int64), "err_pos_mm_nominal": train_nom.mean(1),
                 "err_pos_mm_calibrated": train_cal.mean(1),
                 "heldout_pos_mm_nominal": cv["heldout_mm_nominal"].mean(1),
                 "heldout_pos_mm_calibrated": cv["heldout_mm_calibrated"].mean(1),
                 "robust_weight": result.pair_weights["arm"]}
    if meas.poses is not None:
        meas_cols.update(err_rot_mrad_nominal=rotation_errors(pred0, meas), err_rot_mrad_calibrated=rotation_errors(pred, meas),
                         heldout_rot_mrad_nominal=cv["heldout_mrad_nominal"],
                         heldout_rot_mrad_calibrated=cv["heldout_mrad_calibrated"])
        for when, label in (("before", "nominal"), ("after", "calibrated")):
            summ[f"rms_err_rot_mrad_{when}"] = float(np.sqrt(np.mean(meas_cols[f"err_rot_mrad_{label}"] ** 2)))
    with results.writing(out, "tracker", [inputs.urdf, inputs.measurements]) as w:
        w.table("parameters", parameter_table(setup.model, chain))
        w.table("directions", directions_table(chain.directions(setup.model.nominal)))
        w.table("history", result.history)
        w.table("singular_values", singular_values_table(chain))
        w.table("measurements", meas_cols)
        w.table("frames_fitted", frames_table(cal.frames, cal.nominal_frames))
        finish(w, setup.description.text, setup.model, cal.chain_params, summ, t0, report)
    return summ