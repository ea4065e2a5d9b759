"""The ``poecal calibrate`` job: a URDF and walking logs in, a calibrated URDF and result tables out.

:func:`prepare` reads the files and hands the logs to :func:`prepare_logs`, the walking pipeline from memory
(the simulator, the studies and the clock search call it directly). Everything is computed before anything is
written, and the result folder is replaced as a whole (:mod:`poecal.results`).
"""

from __future__ import annotations

import os
import time
import warnings
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import InputError, MisfitError, PoecalWarning, SolveError, option
from ..estimation import evaluate, solve
from ..estimation import scale as scale_mod
from ..estimation.problem import Observations
from ..geometry import urdf
from ..geometry.chain import COMPONENT_UNITS, COMPONENTS, Model
from ..geometry.robot import Robot, RobotSpec
from ..outputs import results
from ..walking import data, pairs, rosbag

MIN_PAIRS = 12  # below this a 90-parameter fit is not worth attempting
# pair strategies that do not match the odometry's noise: allowed, with the reason to reconsider
PAIRS_NOTES = {
    ("span", "increment"): "span pairs of frame-to-frame odometry share increments, which least squares does not "
                           "model: the reported std is optimistic; consecutive pairs carry the same information",
    ("consecutive", "pose"): "consecutive pairs of per-pose odometry share frames, and 1/30 s apart carry little "
                             f"signal; {option('strategy', 'anchored')} models per-pose noise exactly",
    ("span", "pose"): "span pairs of per-pose odometry share frames: the reported std is optimistic; "
                      f"{option('strategy', 'anchored')} models per-pose noise exactly",
}


@dataclass(frozen=True)
class Inputs:
    """What ``poecal calibrate`` reads: the robot, its logs, and how they become pairs."""

    robot: RobotSpec
    joints: Path | None = None
    poses: Path | None = None
    bag: "rosbag.BagSource | None" = None  # instead of joints and poses: a ROS 2 bag
    pairs: pairs.PairOptions = field(default_factory=pairs.PairOptions)
    time_unit: str = "s"  # of both logs' stamps: s, ms, us, ns
    clock_offset_search_s: float | None = None  # estimate the camera's lag within this distance of the given one
    estimate_odometry_scale: bool = False  # estimate the odometry's scale (from pairs.odometry_scale on)

    def __post_init__(self):
        if (self.bag is None) == (self.joints is None or self.poses is None):
            raise InputError("give the joint log and the camera poses, or a bag (not both)")

    def files(self) -> list[Path]:
        return [p for p in (self.robot.urdf, self.joints, self.poses, self.bag and self.bag.path) if p is not None]

    def describe(self) -> str:
        return self.bag.path.name if self.bag is not None else f"{self.joints.name}, {self.poses.name}"

    def to_json(self) -> dict:
        return {"robot": self.robot.to_json(), "joints": str(self.joints) if self.joints else None,
                "poses": str(self.poses) if self.poses else None,
                "bag": {**asdict(self.bag), "path": str(self.bag.path)} if self.bag else None,
                "pairs": asdict(self.pairs), "time_unit": self.time_unit,
                "clock_offset_search_s": self.clock_offset_search_s}


@dataclass(frozen=True, eq=False)
class Prepared:
    """The robot setup and the measurement pairs, ready to solve."""

    robot: Robot
    walking: pairs.WalkingData
    observations: Observations
    joints: data.JointLog  # the joint log read, for re-synchronisation (clock offset search)
    poses: data.PoseLog
    inputs: Inputs | None = None

    @property
    def model(self) -> Model:
        return self.robot.model

    @property
    def options(self) -> pairs.PairOptions:
        return self.walking.options


def read_logs(inputs: Inputs, robot: Robot) -> tuple[data.JointLog, data.PoseLog, dict]:
    """The joint log and camera poses of ``inputs`` (files or a bag), with the columns ``robot`` needs, and an
    account of the source (the bag's topics, counts and what was skipped)."""
    names = list(robot.joint_names) + [j for j in robot.leg_joint_names if j not in robot.joint_names]
    keep = list(inputs.pairs.contacts) if inputs.pairs.contacts else []
    if inputs.bag is not None:
        if keep:
            raise InputError(f"{inputs.bag.path}: {option('contacts')} are read from a joint log, not a bag")
        walk = rosbag.read(inputs.bag, names, frozen=robot.spec.freeze, angular=robot.angular_joints)
        return walk.joints, walk.poses, walk.report
    joints = data.read_joints(inputs.joints, names, frozen=robot.spec.freeze, angular=robot.angular_joints,
                              keep=keep, time_unit=inputs.time_unit)
    poses = data.read_poses(inputs.poses, time_unit=inputs.time_unit)
    return joints, poses, {"joints": str(inputs.joints), "poses": str(inputs.poses)}


def prepare_logs(robot: Robot, joints: data.JointLog, poses: data.PoseLog,
                 options: pairs.PairOptions = pairs.PairOptions(), inputs: Inputs | None = None,
                 source: dict | None = None) -> Prepared:
    """The walking pipeline from memory: logs -> support phases -> pairs -> the solver's observations."""
    wd = pairs.walking_pairs(joints, poses, robot.support, options)
    if source is not None:
        wd.summary["source"] = source
    n = len(wd.pairs)
    if n < MIN_PAIRS:
        c = wd.pairs.counts()
        raise InputError(f"{poses.path}: only {n} single-support pair(s) (left {c['left']}, right {c['right']}); "
                         f"need at least {MIN_PAIRS}: check {option('epsilon_m')} ({options.epsilon_m} m), the "
                         f"foot links and {option('clock_offset_s')}, or record a longer walk")
    return Prepared(robot, wd, Observations.from_walking(wd, robot.model), joints, poses, inputs)


def prepare(inputs: Inputs) -> Prepared:
    """Read the URDF and the logs of ``inputs`` and run the walking pipeline."""
    robot = Robot.load(inputs.robot)
    joints, poses, source = read_logs(inputs, robot)
    return prepare_logs(robot, joints, poses, inputs.pairs, inputs, source)


# ----------------------------------------------------------------------------------------------------------------
# the result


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
    import json

    keys = ("direction", "label", "lead", "estimate_mm", "std_mm", "prior_std_mm", "actual_mm")
    cols = {k: np.array([d[k] for d in directions]) for k in keys}
    cols["terms"] = np.array([json.dumps(d["terms"]) for d in directions])
    return cols


def pair_errors(prep: Prepared, params) -> tuple[np.ndarray, np.ndarray]:
    """(position mm, orientation mrad) errors of ``params`` on every training pair, in table order."""
    t = prep.walking.pairs
    pos, rot = np.zeros(len(t)), np.zeros(len(t))
    for foot, chain in prep.model.chains.items():
        m = t.foot == foot
        qa, qb, dg = t.select(m).arrays(chain.joint_names)
        pos[m], rot[m] = evaluate.pair_errors(chain, qa, qb, dg, params)
    return pos, rot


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
    """What the fit decided, in the names every output uses: ``rank`` directions the data determine (std at
    most half the prior's, or within ``max_std`` when truncating), ``unidentifiable_weak`` the walk sees but
    does not determine (the prior holds them, or truncation keeps them at nominal), ``unidentifiable_structural``
    that relative poses cannot see."""
    ident = result.identifiability
    x = result.extra
    estimator = {"kind": x.get("estimator", settings.estimator), "noise_scale": result.sigma_scale}
    if "prior_std" in x:
        estimator.update(prior_std=x["prior_std"], prior_groups=x.get("prior_groups"),
                         log_evidence=x.get("log_evidence"))
    if estimator["kind"] == "truncate":
        estimator["max_std_m_equivalent"] = settings.max_std
    return {
        "parameters": len(model.param_names),
        "estimator": estimator,
        "rank": ident.rank,
        "structural_rank": ident.structural_rank,
        "condition_number": ident.condition_number,
        "unidentifiable_directions": [d["label"] for d in ident.null_directions],
        "unidentifiable_structural": sum(d["kind"] == "structural" for d in ident.null_directions),
        "unidentifiable_weak": sum(d["kind"] == "weak" for d in ident.null_directions),
        "base_parameters": list(ident.base_parameters),
        "cost_before": result.cost_initial,
        "cost_after": result.cost_final,
        "sigma_scale": result.sigma_scale,
        "solver": settings.solver,
        "solver_status": result.status,
        "iterations": result.iterations,
        "settings": asdict(settings),
        "solve_time_s": result.wall_time_s,
    }


def summary(prep: Prepared, result: solve.Result, pairs_cols: dict, settings: solve.Settings) -> dict:
    moved = pairs_cols["frame_a"] != pairs_cols["frame_b"]  # not an anchored phase's first frame with itself
    out = {"pairs": prep.walking.summary["pairs"], "data": prep.walking.summary,
           "pair_options": asdict(prep.options)}
    out.update(fit_summary(prep.model, result, settings))
    out.update({
        "rms_err_pos_mm_before": _rms(pairs_cols["err_pos_mm_nominal"][moved]),
        "rms_err_pos_mm_after": _rms(pairs_cols["err_pos_mm_calibrated"][moved]),
        "rms_err_rot_mrad_before": _rms(pairs_cols["err_rot_mrad_nominal"][moved]),
        "rms_err_rot_mrad_after": _rms(pairs_cols["err_rot_mrad_calibrated"][moved]),
    })
    return out


def write_results(out: str | os.PathLike, prep: Prepared, result: solve.Result, settings: solve.Settings,
                  t_start: float, actual: np.ndarray | None = None, extra_summary: dict | None = None,
                  clock=None, extra_files: Callable[[Path], list[str]] | None = None, report: bool = True,
                  evaluation: dict | None = None) -> dict:
    """Write the result folder of a walking calibration (all-or-nothing); returns the summary.

    ``extra_files(staging_folder)`` may write more files into the result and return their names."""
    pdf = pairs_table(prep, result)
    summ = summary(prep, result, pdf, settings)
    spec = prep.robot.spec
    summ["robot"] = {**spec.to_json(), "urdf": results.NOMINAL_URDF, "source_urdf": str(spec.urdf),
                     "actual_parameters": None}
    summ["inputs"] = prep.inputs.to_json() if prep.inputs is not None else None
    summ["clock_offset"] = {"offset_s": prep.options.clock_offset_s, "estimated": clock is not None,
                            "std_s": clock.std_s if clock is not None else None}
    summ.update(extra_summary or {})
    sv = {"index": np.arange(result.identifiability.singular_values.size),
          "singular_value": result.identifiability.singular_values}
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
        w.table("singular_values", sv)
        w.table("directions", directions_table(directions))
        if evaluation is not None:
            w.table("evaluation", evaluation)
        if clock is not None:
            w.table("clock_offset", clock.profile)
        w.text(results.NOMINAL_URDF, prep.robot.description.text)
        w.text(results.CALIBRATED_URDF, urdf.export_text(prep.model, result.params))
        summ["wall_time_s"] = time.perf_counter() - t_start
        w.json(results.SUMMARY, summ)
        if report:
            from ..outputs import report as report_mod

            w.derived += report_mod.render_into(w.folder, summ)
    return summ


def check_result(result: solve.Result) -> None:
    if result.status == "stalled" and not result.cost_final < result.cost_initial:
        raise SolveError(f"the {result.solver} solver stalled without reducing the cost "
                         f"({result.cost_initial:.6g}); try {option('solver', 'lm')} or ipopt, or check the data")


def nominal_noise_scale(robot: Robot, joints: data.JointLog, poses: data.PoseLog, options: pairs.PairOptions,
                        settings: solve.Settings) -> float:
    """The residuals' size at nominal in units of the stated noise (median pair, robust to outliers)."""
    from ..estimation.problem import Problem

    prep = prepare_logs(robot, joints, poses, options)
    prob = Problem.build(robot.model, prep.observations, settings.sigma_rot_rad, settings.sigma_trans_m,
                         compile=settings.compiled)
    u = np.concatenate(list(prob.pair_norms(robot.model.nominal, prob.workspace()).values()))
    return float(np.median(u) / solve.MEDIAN_CHI6)


def diagnose(prep: Prepared, settings: solve.Settings) -> list[str]:
    """Likely causes of a misfit, each tried on the data: the residuals at nominal if the quaternions were
    w x y z, the legs' joint columns swapped, the positions in millimetres, or the camera lagging (or leading)
    by up to 0.1 s; a variant that halves them is named first, then the causes the data cannot test."""
    from ..geometry import lie

    robot, joints, poses, o = prep.robot, prep.joints, prep.poses, prep.options

    def scale(j=joints, p=poses, opts=o):
        try:
            return nominal_noise_scale(robot, j, p, opts, settings)
        except InputError:
            return float("inf")

    base = scale()
    T = poses.T_world_camera
    q = np.asarray(lie.quat_from_matrix(T[:, :3, :3])).reshape(-1, 4)  # w x y z as read (file x y z w)
    wxyz = T.copy()
    wxyz[:, :3, :3] = np.asarray(lie.matrix_from_quat(q[:, [1, 2, 3, 0]])).reshape(-1, 3, 3)
    mm = T.copy()
    mm[:, :3, 3] *= 1e-3
    left, right = robot.model.chains["left"].joint_names, robot.model.chains["right"].joint_names
    swap = {a: b for a, b in zip(left, right) if a != b} | {b: a for a, b in zip(left, right) if a != b}
    cols = [joints.joint_names.index(swap.get(j, j)) for j in joints.joint_names]
    swapped = replace(joints, q=joints.q[:, cols])
    candidates = [
        ("the poses' quaternions are w x y z, not x y z w (reorder the columns to qx qy qz qw)",
         scale(p=replace(poses, T_world_camera=wxyz))),
        ("the left and right legs' joint columns are swapped", scale(j=swapped)),
        ("the poses' positions are millimetres (poses are metres)", scale(p=replace(poses, T_world_camera=mm))),
    ]
    lags = [(d, scale(opts=replace(o, clock_offset_s=o.clock_offset_s + d)))
            for d in (-0.1, -0.05, -0.02, 0.02, 0.05, 0.1)]
    d, best = min(lags, key=lambda x: x[1])
    candidates.append((f"the camera clock is off by about {d * 1e3:+.0f} ms (give "
                       f"{option('clock_offset_s', 'auto')})", best))
    found = [f"{why} (read so, the residuals at nominal are {s:.2g}x the stated noise instead of {base:.2g}x)"
             for why, s in sorted(candidates, key=lambda x: x[1]) if s < base / 2]
    generic = ["a wrong camera link (the odometry's frame is another link)", "a wrong URDF or foot links",
               "odometry noise far above the stated (give the real one with "
               f"{option('sigma_trans_m')})"]
    return found + generic


def check_misfit(prep: Prepared, result: solve.Result, settings: solve.Settings, accept: bool = False) -> str | None:
    """A one-line error when the data contradict the model far beyond the stated noise: the calibrated
    residuals stay far above it, or the fit needs joint origins moved implausibly far (or, with ``accept``,
    the same text as a warning to record); None when the fit is consistent."""
    change = evaluate.largest_change_m(prep.model.nominal, result.params)
    prior_m = (result.extra.get("prior_std") or {}).get("metre_equivalent", 0.0) \
        if result.extra.get("estimator") == "evidence" else 0.0
    if (result.sigma_scale <= evaluate.MISFIT_SCALE and change <= evaluate.MAX_CHANGE_M
            and prior_m <= evaluate.MAX_PRIOR_STD_M):
        return None
    causes = diagnose(prep, settings)
    if result.sigma_scale > evaluate.MISFIT_SCALE:
        what = f"after calibration the residuals are {result.sigma_scale:.3g}x the stated noise (about 1 expected)"
    else:
        what = (f"explaining them needs a joint origin moved by {change * 1e3:.0f} mm(-equivalent)"
                + (f" and a prior of {prior_m * 1e3:.0f} mm" if prior_m > evaluate.MAX_PRIOR_STD_M else "")
                + ", far beyond a bent robot")
    text = f"the data contradict the model: {what}; likely causes: {'; '.join(causes)}"
    if accept:
        return text
    raise MisfitError(f"{text}; fix the input, or keep this result with {option('accept_misfit')}")


def run(inputs: Inputs, settings: solve.Settings, out: str | os.PathLike,
        progress: Callable[[str], None] | None = None, report: bool = True, accept_misfit: bool = False) -> dict:
    """Prepare, solve and write; returns the summary."""
    from . import clock as clock_mod

    t0 = time.perf_counter()
    say = progress or (lambda _msg: None)
    results.check_destination(out, inputs.files(), "walking")
    if inputs.estimate_odometry_scale and settings.estimator == "truncate":
        raise InputError(f"{option('odometry_scale', 'auto')} is estimated through the prior on the link lengths; "
                         f"not with {option('max_std')} (truncation): drop it, or give the scale")
    say(f"reading {inputs.robot.urdf.name}, {inputs.describe()}")
    note = PAIRS_NOTES.get((inputs.pairs.strategy, inputs.pairs.odometry))
    if note:
        say(f"note: {note}")
    prep = prepare(inputs)
    c = prep.walking.summary["pairs"]
    say(f"{c['left']} left / {c['right']} right pairs; building the residual functions (first run of a robot "
        "takes a few seconds)")
    clock = None
    if inputs.clock_offset_search_s is not None:
        clock = clock_mod.estimate_clock_offset(prep, settings, inputs.clock_offset_search_s, say)
        say(f"clock offset: camera lags {clock.offset_s * 1e3:.2f} +- {clock.std_s * 1e3:.2f} ms; pairs again there")
        prep = prepare_logs(prep.robot, prep.joints, prep.poses,
                            replace(inputs.pairs, clock_offset_s=clock.offset_s), inputs, prep.walking.summary.get("source"))
    scale_found = None
    if inputs.estimate_odometry_scale:
        scale_found = scale_mod.estimate(prep.model, prep.walking, settings, start=inputs.pairs.odometry_scale)
        say(f"odometry scale: {scale_found.scale:.4f} +- {scale_found.std:.4f} (the evidence's maximum); pairs "
            "again at it")
        prep = prepare_logs(prep.robot, prep.joints, prep.poses,
                            replace(prep.options, odometry_scale=scale_found.scale), inputs,
                            prep.walking.summary.get("source"))
    try:
        result = solve.fit(prep.model, prep.observations, settings, progress=say)
    except SolveError as e:  # nothing determined: a misfit far above the noise is the likelier story
        at_nominal = nominal_noise_scale(prep.robot, prep.joints, prep.poses, prep.options, settings)
        if at_nominal > 10 * evaluate.MISFIT_SCALE:
            raise MisfitError(f"the data contradict the model: the residuals are {at_nominal:.3g}x the stated noise "
                              f"and no calibration explains them; likely causes: {'; '.join(diagnose(prep, settings))}"
                              ) from None
        raise e from None
    check_result(result)
    misfit = check_misfit(prep, result, settings, accept_misfit)
    if misfit:
        warnings.warn(misfit, PoecalWarning, stacklevel=2)
    hint = None
    if clock is None:  # a lag the user did not give and did not ask to estimate: is the clock plausible?
        hint = clock_mod.lag_hint(prep, settings)
        if hint:
            warnings.warn(hint, PoecalWarning, stacklevel=2)
    scale_summary = {"value": prep.options.odometry_scale, "estimated": scale_found is not None}
    if scale_found is not None:
        scale_summary.update(scale_found.to_json())
    say("writing the result")
    return write_results(out, prep, result, settings, t0, clock=clock, report=report,
                         extra_summary={"misfit": misfit, "clock_hint": hint, "odometry_scale": scale_summary})
