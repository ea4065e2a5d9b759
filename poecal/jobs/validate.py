"""The ``poecal validate`` job: a result's predictions on data it was not calibrated on.

A tracker result predicts new postures' marker points (or body poses) with its calibrated chain (read from its
``calibrated.urdf``: what is deployed is what is checked) and the tracker frame and marker body fitted with it;
the baseline is the nominal chain with the frames fitted to it on the same training data. A walking result
predicts a new walk's single-support pairs with its calibrated URDF against the nominal one.

Either way the rows go to ``RESULT/validation.parquet`` (recorded in the manifest as derived: the next
calibration into the folder replaces it) and the summary returned holds the mean, RMS and maximum errors and the
verdict (:func:`poecal.estimation.evaluate.paired_verdict`: better, worse or no change beyond the noise, over the
independent phases or postures; also in the table's metadata, ``poecal.verdict``).
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path
from typing import Callable

import numpy as np

from .. import files
from ..errors import InputError, PoecalWarning, option
from ..estimation import evaluate, pipeline, tracker_fit, tracking
from ..estimation.pipeline import WalkSource
from ..geometry import inertia
from ..geometry.robot import Robot
from ..outputs import results, stored
from ..walking import data

__all__ = ["stats", "VALIDATION_JSON", "check_output", "validate_tracker", "validate_walking", "run"]


def stats(x) -> dict:
    """``{"mean", "rms", "max"}`` of the errors ``x``."""
    x = np.asarray(x, float)
    return {"mean": float(x.mean()), "rms": float(np.sqrt(np.mean(x**2))), "max": float(x.max())}


VALIDATION_JSON = "validation.json"


def check_output(res: results.ResultFolder, out: str | os.PathLike | None) -> None:
    """Before any work: ``out`` a folder a validation may be written to, or (no ``out``) the result folder one
    that can take its ``validation.parquet``."""
    if out is not None:
        results.check_destination(out, [res.folder], "validation")
    elif not os.access(res.folder, os.W_OK | os.X_OK):
        raise InputError(f"{res.folder}: cannot write validation.parquet into the result (read-only); give "
                         f"{option('out', 'FOLDER')} for the validation")


def _write(res: results.ResultFolder, columns: dict, out: str | os.PathLike | None, summary: dict) -> Path:
    """The validation's rows: into ``out`` (a folder of its own, with the summary), or into the result folder
    (recorded there as derived: the next calibration into the folder replaces it)."""
    name = results.TABLES["validation"]
    meta = {"verdict": summary["verdict"]} if "verdict" in summary else None
    if out is not None:
        with results.writing(out, "validation", [res.folder]) as w:
            w.table("validation", columns, meta)
            w.json(VALIDATION_JSON, {**summary, "result": str(res.folder), "table": str(Path(out) / name)})
        return Path(out) / name
    path = res.folder / name
    files.write_table(path, columns, meta)
    results.register_derived(res.folder, [path.name])
    return path


def _same_file(a, b) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except (OSError, TypeError):
        return False


# ----------------------------------------------------------------------------------------------------------------
# tracker results


def validate_tracker(res: results.ResultFolder, measurements: Path, say, dest=None) -> dict:
    summ = res.summary
    nominal, calibrated, robot, nom_desc = stored.tracker_models(res)
    chain = nominal.chains["arm"]
    meas = data.read_measurements(measurements, chain.joint_names, robot.get("freeze") or {}, nominal.mimic)
    kind = "points" if meas.points is not None else "pose"
    if kind != summ["measured"]:
        raise InputError(f"{measurements}: measures {'marker points' if kind == 'points' else 'a pose'}, the result "
                         f"was calibrated on {'marker points' if summ['measured'] == 'points' else 'poses'}; give "
                         "measurements of the same marker")
    if kind == "points" and list(meas.point_ids) != list(summ["points"]):
        raise InputError(f"{measurements}: has marker points {list(meas.point_ids)}, the result was calibrated on "
                         f"{summ['points']}; give the same markers (x1,y1,z1 ... numbered as in training)")
    cols = res.columns("frames_fitted")
    frames_cal = tracker_fit.frames_from_table(cols, "calibrated")
    frames_nom = tracker_fit.frames_from_table(cols, "nominal")
    comp = (summ.get("compliance") or {}).get("values_rad_per_Nm") or {}
    torque = None
    if comp:
        torque = inertia.gravity_torques(nom_desc, chain.joint_names, meas.q, robot["base"],
                                          tuple(robot.get("gravity", (0.0, 0.0, -1.0))), robot.get("freeze") or {})
    pred_cal = tracking.predict(calibrated, calibrated.nominal, frames_cal, meas.q, comp, torque)
    pred_nom = tracking.predict(nominal, nominal.nominal, frames_nom, meas.q)
    e_cal, e_nom = tracker_fit.point_errors(pred_cal, meas), tracker_fit.point_errors(pred_nom, meas)
    N, M = e_cal.shape
    columns = {"row": np.repeat(meas.rows.astype(np.int64), M),
               "point": np.tile(np.array(meas.point_ids if kind == "points" else [0], np.int64), N),
               "err_pos_mm_nominal": e_nom.reshape(-1), "err_pos_mm_calibrated": e_cal.reshape(-1)}
    out = {"kind": "tracker", "measurements": str(measurements), "postures": N,
           "err_pos_mm": {"nominal": stats(e_nom), "calibrated": stats(e_cal)}}
    if kind == "pose":
        r_cal, r_nom = tracker_fit.rotation_errors(pred_cal, meas), tracker_fit.rotation_errors(pred_nom, meas)
        columns.update(err_rot_mrad_nominal=r_nom, err_rot_mrad_calibrated=r_cal)
        out["err_rot_mrad"] = {"nominal": stats(r_nom), "calibrated": stats(r_cal)}
    out["verdict"] = evaluate.paired_verdict(e_nom.mean(axis=1), e_cal.mean(axis=1), np.arange(N)).to_json()
    if N >= 2:
        p_cal = tracker_fit.pair_errors(calibrated, calibrated.nominal, frames_cal, meas, comp, torque)
        p_nom = tracker_fit.pair_errors(nominal, nominal.nominal, frames_nom, meas)
        out["pairs_pos_mm"] = {"nominal": stats(p_nom), "calibrated": stats(p_cal)}
    if _same_file(measurements, (summ.get("inputs") or {}).get("measurements")):
        out["note"] = "these are the measurements the result was calibrated on: a training check, not a held-out one"
    out["table"] = str(_write(res, columns, dest, out))
    return out


# ----------------------------------------------------------------------------------------------------------------
# walking results


def validate_walking(res: results.ResultFolder, walk: WalkSource, say, dest=None) -> dict:
    summ = res.summary
    nominal = Robot.load(res.robot_spec("nominal"))
    calibrated = Robot.load(res.robot_spec("calibrated"))
    if nominal.model.param_names != calibrated.model.param_names:
        raise InputError(f"{res.folder / results.CALIBRATED_URDF}: its chains differ from the nominal URDF's; run "
                         "the calibration again")
    prep, source = stored.read_walk(res, walk, nominal, "nominal", say)
    compliant = list((summ.get("compliance") or {}).get("joints") or [])
    if compliant:
        warnings.warn(f"{res.folder}: the calibration modelled the compliance of {', '.join(compliant)}, which "
                      "validation does not apply: the calibrated links predict from the encoders as read, not the "
                      "link angles they were fitted on", PoecalWarning, stacklevel=2)
    t = prep.walking.pairs
    columns = t.columns()
    for label, params in (("nominal", nominal.model.nominal), ("calibrated", calibrated.model.nominal)):
        columns[f"err_pos_mm_{label}"], columns[f"err_rot_mrad_{label}"] = pipeline.pair_errors(prep, params)
    moved = columns["frame_a"] != columns["frame_b"]
    out = {"kind": "walking", "source": source, "pairs": prep.walking.summary["pairs"],
           "err_pos_mm": {k: stats(columns[f"err_pos_mm_{k}"][moved]) for k in ("nominal", "calibrated")},
           "err_rot_mrad": {k: stats(columns[f"err_rot_mrad_{k}"][moved]) for k in ("nominal", "calibrated")}}
    # the pairs of one support phase share its sole and frames: the phases are the independent units
    phase = np.char.add(np.asarray(columns["foot"], str), np.asarray(columns["phase"]).astype(str))
    out["verdict"] = evaluate.paired_verdict(columns["err_pos_mm_nominal"][moved],
                                             columns["err_pos_mm_calibrated"][moved], phase[moved]).to_json()
    trained = (summ.get("inputs") or {})
    if walk.joints is not None and _same_file(walk.joints, trained.get("joints")):
        out["note"] = "this is the walk the result was calibrated on: a training check, not a held-out one"
    out["table"] = str(_write(res, columns, dest, out))
    return out


def run(result: str | Path, measurements: Path | None = None, walk: WalkSource | None = None,
        progress: Callable[[str], None] | None = None, out: str | os.PathLike | None = None) -> dict:
    """Validate the result folder ``result`` on new tracker ``measurements`` or a new ``walk``; the rows go to
    ``out`` (a validation folder) or, by default, into the result folder."""
    say = progress or (lambda _m: None)
    res = results.read(result)
    check_output(res, out)
    if res.kind == "tracker":
        if measurements is None:
            raise InputError(f"{result}: is a tracker result; validate it with new measurements (M.csv)")
        return validate_tracker(res, Path(measurements), say, out)
    if walk is None:
        raise InputError(f"{result}: is a walking result; validate it on a new walk (its joint log and camera poses, "
                         "or a bag)")
    return validate_walking(res, walk, say, out)
