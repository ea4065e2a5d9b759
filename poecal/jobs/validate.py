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
from dataclasses import replace
from pathlib import Path
from typing import Callable

import numpy as np

from .. import files
from ..errors import InputError, PoecalWarning, option
from ..estimation import evaluate, pipeline, tracker_fit, tracking
from ..estimation.pipeline import WalkSource
from ..geometry import inertia, lie
from ..geometry.robot import Robot
from ..outputs import report, results, stored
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
    meta = {k: summary[k] for k in ("verdict", "note", "measurements", "source") if k in summary} or None
    if out is not None:
        with results.writing(out, "validation", [res.folder]) as w:
            w.table("validation", columns, meta)
            w.json(VALIDATION_JSON, {**summary, "result": str(res.folder), "table": str(Path(out) / name)})
        return Path(out) / name
    path = res.folder / name
    files.write_table(path, columns, meta)
    results.register_derived(res.folder, [path.name])
    if (res.folder / results.REPORT).is_file():  # the result's report shows its validation
        report.render(res.folder)
    return path


def _same_file(a, b) -> bool:
    try:
        return Path(a).resolve() == Path(b).resolve()
    except (OSError, TypeError):
        return False


# ----------------------------------------------------------------------------------------------------------------
# tracker results


def validate_tracker(res: results.ResultFolder, measurements: Path, say, dest=None, reregister: bool = True) -> dict:
    """The result's chains on new postures. A tracker is set up again between sessions (a total station
    re-stationed, a mocap system re-calibrated), so by default each chain's tracker frame and marker are fitted
    again on the new postures (``reregister``: what is left is the arm's error); the errors with the training's
    frames (what a tracker that did not move would see) are reported beside them, with how far the re-fitted
    tracker frame moved."""
    summ = res.summary
    nominal, calibrated, robot, nom_desc = stored.tracker_models(res)
    chain = nominal.chains["arm"]
    meas = data.read_measurements(measurements, chain.joint_names, robot.get("freeze") or {}, nominal.mimic,
                                  "add them: the result's chain moves these joints (the joints it was calibrated "
                                  "with frozen need no column)")
    kind = "points" if meas.points is not None else "pose"
    cols = res.columns("frames_fitted")
    kept = {"calibrated": tracker_fit.frames_from_table(cols, "calibrated"),
            "nominal": tracker_fit.frames_from_table(cols, "nominal")}
    if kind != summ["measured"]:
        if not (summ["measured"] == "pose" and meas.points.shape[1] == 1):
            raise InputError(f"{measurements}: measures {'marker points' if kind == 'points' else 'a pose'}, the "
                             f"result was calibrated on {'marker points' if summ['measured'] == 'points' else 'poses'}"
                             "; give measurements of the same marker (a pose result also takes the body's position "
                             "alone, as x1,y1,z1)")
        # the body's position is its origin: the pose-trained body predicts it as a point
        kept = {k: {"X": f["X"], "markers": f["Y"][None, :3, 3]} for k, f in kept.items()}
        say("the measurements are the marker body's position: predicted as the body's origin")
    elif kind == "points" and list(meas.point_ids) != list(summ["points"]):
        raise InputError(f"{measurements}: has marker points {list(meas.point_ids)}, the result was calibrated on "
                         f"{summ['points']}; give the same markers (x1,y1,z1 ... numbered as in training)")
    comp = (summ.get("compliance") or {}).get("values_rad_per_Nm") or {}
    torque = None
    if comp:
        torque = inertia.gravity_torques(nom_desc, chain.joint_names, meas.q, robot["base"],
                                          tuple(robot.get("gravity", (0.0, 0.0, -1.0))), robot.get("freeze") or {})
    models = {"nominal": (nominal, {}, None), "calibrated": (calibrated, comp, torque)}
    frames = kept
    if reregister:
        frames = {k: _session_frames(m, meas, c, t, kept[k], measurements) for k, (m, c, t) in models.items()}

    def errors(which_frames):
        pred = {k: tracking.predict(m, m.nominal, which_frames[k], meas.q, c, t) for k, (m, c, t) in models.items()}
        return pred, {k: tracker_fit.point_errors(p, meas) for k, p in pred.items()}

    pred, err = errors(frames)
    N, M = err["calibrated"].shape
    columns = {"row": np.repeat(meas.rows.astype(np.int64), M),
               "point": np.tile(np.array(meas.point_ids if kind == "points" else [0], np.int64), N),
               "err_pos_mm_nominal": err["nominal"].reshape(-1), "err_pos_mm_calibrated": err["calibrated"].reshape(-1)}
    out = {"kind": "tracker", "measurements": str(measurements), "postures": N,
           "frames": "re-registered" if reregister else "training",
           "err_pos_mm": {k: stats(err[k]) for k in ("nominal", "calibrated")}}
    if kind == "pose":
        rot = {k: tracker_fit.rotation_errors(pred[k], meas) for k in models}
        columns.update(err_rot_mrad_nominal=rot["nominal"], err_rot_mrad_calibrated=rot["calibrated"])
        out["err_rot_mrad"] = {k: stats(rot[k]) for k in ("nominal", "calibrated")}
    out["verdict"] = evaluate.paired_verdict(err["nominal"].mean(axis=1), err["calibrated"].mean(axis=1),
                                             np.arange(N)).to_json()
    if reregister:
        _, err_kept = errors(kept)
        for k in models:
            columns[f"err_pos_mm_{k}_training_frames"] = err_kept[k].reshape(-1)
        out["training_frames"] = {
            "err_pos_mm": {k: stats(err_kept[k]) for k in ("nominal", "calibrated")},
            "verdict": evaluate.paired_verdict(err_kept["nominal"].mean(axis=1), err_kept["calibrated"].mean(axis=1),
                                               np.arange(N)).to_json()}
        out["tracker_moved"] = {k: _moved(kept[k]["X"], frames[k]["X"]) for k in models}
    if N >= 2:
        out["pairs_pos_mm"] = {k: stats(tracker_fit.pair_errors(m, m.nominal, frames[k], meas, c, t))
                               for k, (m, c, t) in models.items()}
    if _same_file(measurements, (summ.get("inputs") or {}).get("measurements")):
        out["note"] = "these are the measurements the result was calibrated on: a training check, not a held-out one"
    out["table"] = str(_write(res, columns, dest, out))
    return out


def _session_frames(model, meas: data.Measurements, comp, torque, kept: dict, path: Path) -> dict:
    """The tracker frame and marker body of ``model`` (with its compliance) fitted on a new session."""
    unknowns = 6 + (kept["markers"].size if "markers" in kept else 6)
    if meas.equations <= unknowns:
        raise InputError(f"{path}: {meas.count} postures cannot fit the tracker frame and marker again ({unknowns} "
                         f"unknowns); give more postures, or {option('same_tracker')} if the tracker did not move")
    q = np.array(meas.q, float)
    chain = model.chains["arm"]
    for j, c in comp.items():
        q[:, chain.joint_names.index(j)] += c * torque[:, chain.joint_names.index(j)]
    return tracker_fit.frames_fit(model, replace(meas, q=q), tracker_fit.TRACKER_SETTINGS)


def _moved(X_train: np.ndarray, X_new: np.ndarray) -> dict:
    """How far the tracker frame re-fitted on the new session is from the training's: mm and mrad."""
    D = np.linalg.inv(X_train) @ X_new
    return {"trans_mm": float(np.linalg.norm(D[:3, 3]) * 1e3),
            "rot_mrad": float(np.linalg.norm(np.asarray(lie.log(D))[:3]) * 1e3)}


# ----------------------------------------------------------------------------------------------------------------
# walking results


def validate_walking(res: results.ResultFolder, walk: WalkSource, say, dest=None, truth: Path | None = None) -> dict:
    """The result's models on a new walk's pairs against its odometry, and with ``truth`` (a ``poecal simulate``
    folder of the walk) against the simulated robot's actual kinematics too (no odometry noise in those)."""
    summ = res.summary
    nominal = Robot.load(res.robot_spec("nominal"))
    calibrated = Robot.load(res.robot_spec("calibrated"))
    if nominal.model.param_names != calibrated.model.param_names:
        raise InputError(f"{res.folder / results.CALIBRATED_URDF}: its chains differ from the nominal URDF's; run "
                         "the calibration again")
    actual = _truth_parameters(res, nominal, truth) if truth is not None else None
    prep, source = stored.read_walk(res, walk, nominal, "nominal", say)
    compliant = list((summ.get("compliance") or {}).get("joints") or [])
    if compliant:
        warnings.warn(f"{res.folder}: the calibration modelled the compliance of {', '.join(compliant)}, which "
                      "validation does not apply: the calibrated links predict from the encoders as read, not the "
                      "link angles they were fitted on", PoecalWarning, stacklevel=2)
    if (summ.get("contact") or {}).get("kept"):
        warnings.warn(f"{res.folder}: the calibration let the soles move with their measured wrenches, which "
                      "validation does not apply: the calibrated links predict the walk on fixed soles",
                      PoecalWarning, stacklevel=2)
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
    if actual is not None:
        for label, params in (("nominal", nominal.model.nominal), ("calibrated", calibrated.model.nominal)):
            columns[f"err_pos_mm_{label}_truth"], columns[f"err_rot_mrad_{label}_truth"] = \
                pipeline.truth_errors(prep, params, actual)
        out["truth"] = {
            "folder": str(truth),
            "err_pos_mm": {k: stats(columns[f"err_pos_mm_{k}_truth"][moved]) for k in ("nominal", "calibrated")},
            "err_rot_mrad": {k: stats(columns[f"err_rot_mrad_{k}_truth"][moved]) for k in ("nominal", "calibrated")},
            "verdict": evaluate.paired_verdict(columns["err_pos_mm_nominal_truth"][moved],
                                               columns["err_pos_mm_calibrated_truth"][moved], phase[moved]).to_json()}
    trained = (summ.get("inputs") or {})
    if walk.joints is not None and _same_file(walk.joints, trained.get("joints")):
        out["note"] = "this is the walk the result was calibrated on: a training check, not a held-out one"
    out["table"] = str(_write(res, columns, dest, out))
    return out


def _truth_parameters(res: results.ResultFolder, nominal: Robot, truth: Path) -> np.ndarray:
    """The actual robot's parameters of a ``poecal simulate`` folder, on the result's chains."""
    path = Path(truth) / "actual.urdf"
    if not path.is_file() or not (Path(truth) / "meta.json").is_file():
        raise InputError(f"{truth}: not a poecal simulate folder (no actual.urdf and meta.json); give the folder "
                         "the simulated walk was written to")
    try:
        actual = Robot.load(replace(nominal.spec, urdf=path, add_links=()))
    except InputError as e:
        raise InputError(f"{path}: is not a robot this result can be scored against ({e})") from None
    if actual.model.param_names != nominal.model.param_names:
        raise InputError(f"{path}: its chains differ from the result's; give the simulation of this result's robot")
    return actual.model.nominal


def run(result: str | Path, measurements: Path | None = None, walk: WalkSource | None = None,
        progress: Callable[[str], None] | None = None, out: str | os.PathLike | None = None,
        reregister: bool = True, truth: str | os.PathLike | None = None) -> dict:
    """Validate the result folder ``result`` on new tracker ``measurements`` (``reregister``: the tracker frame
    and marker fitted again on them, :func:`validate_tracker`) or a new ``walk``; the rows go to ``out`` (a
    validation folder) or, by default, into the result folder."""
    say = progress or (lambda _m: None)
    res = results.read(result)
    check_output(res, out)
    if res.kind == "tracker":
        if truth is not None:
            raise InputError(f"{option('truth')} scores a walking result against a poecal simulate folder; {result} "
                             "is a tracker result")
        if measurements is None:
            raise InputError(f"{result}: is a tracker result; validate it with new measurements (M.csv)")
        return validate_tracker(res, Path(measurements), say, out, reregister)
    if walk is None:
        raise InputError(f"{result}: is a walking result; validate it on a new walk (its joint log and camera poses, "
                         "or a bag)")
    if not reregister:
        raise InputError(f"{option('same_tracker')} keeps a tracker result's frames; {result} is a walking result: "
                         "leave it out")
    return validate_walking(res, walk, say, out, Path(truth) if truth is not None else None)
