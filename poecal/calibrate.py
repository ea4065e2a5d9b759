"""The ``poecal calibrate`` job: a URDF and walking logs in, a calibrated URDF and result tables out.

Everything is computed before anything is written; each file is written atomically and ``calibrated.urdf``
last, so a failed or killed run never leaves a calibrated URDF from a failed fit, nor half a file.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable, Mapping

import numpy as np
import pandas as pd

from . import data, evaluate, files, pairs, solve, support, sync, urdf
from .chain import COMPONENT_UNITS, COMPONENTS, Model
from .errors import InputError, SolveError

MIN_PAIRS = 12  # below this a 90-parameter fit is not worth attempting
# pair strategies that do not match the odometry's noise: allowed, with the reason to reconsider
PAIRS_NOTES = {
    ("span", "increment"): "span pairs of frame-to-frame odometry share increments, which least squares does not "
                           "model: the reported std is optimistic; consecutive pairs carry the same information",
    ("consecutive", "pose"): "consecutive pairs of per-pose odometry share frames, and 1/30 s apart carry little "
                             "signal; --pairs anchored models per-pose noise exactly",
    ("span", "pose"): "span pairs of per-pose odometry share frames: the reported std is optimistic; "
                      "--pairs anchored models per-pose noise exactly",
}


@dataclass(frozen=True)
class Inputs:
    urdf: Path
    joints: Path
    poses: Path
    left_foot: str
    right_foot: str
    camera: str
    pelvis: str | None = None  # default: where the two legs meet
    freeze: Mapping[str, float] = field(default_factory=dict)
    epsilon_m: float = support.DEFAULT_EPSILON_M
    strategy: str = "consecutive"
    max_span_s: float = 0.5
    interpolation: str = "cubic"
    bandwidth_s: float | None = None
    clock_offset_s: float = 0.0  # the camera clock's lag behind the joint clock (the start of a search)
    clock_offset_search_s: float | None = None  # estimate the lag within this distance of clock_offset_s
    min_phase_s: float = 0.0
    margin_s: float = 0.0
    contacts: tuple[str, str] | None = None  # joint-log columns of the left/right contact signals
    contact_threshold: float = 0.5
    odometry: str = "increment"  # how the odometry's error behaves: per increment, or per pose (keyframes)


@dataclass(frozen=True, eq=False)
class Prepared:
    """The robot model and the measurement pairs, ready to solve."""

    inputs: Inputs
    robot: urdf.Robot
    model: Model
    support_model: Model
    walking: pairs.WalkingData
    observations: solve.Observations
    joints: data.JointLog | None = None  # the joint log read, for re-synchronisation (clock offset search)


def prepare(inputs: Inputs) -> Prepared:
    robot = urdf.load(inputs.urdf)
    ends = {"left": (inputs.left_foot, inputs.camera), "right": (inputs.right_foot, inputs.camera)}
    model = urdf.build_model(robot, ends, inputs.freeze)
    pelvis = inputs.pelvis or urdf.common_ancestor(robot, inputs.left_foot, inputs.right_foot)
    sup_ends = {"left": (inputs.left_foot, pelvis), "right": (inputs.right_foot, pelvis)}
    on_support = set()
    for a, b in sup_ends.values():
        up, down = urdf.path_joints(robot, a, b)
        on_support |= set(up + down)
    support_model = urdf.build_model(robot, sup_ends, {k: v for k, v in inputs.freeze.items() if k in on_support})
    names = []
    for c in list(model.chains.values()) + list(support_model.chains.values()):
        names += [j for j in c.joint_names if j not in names]
    angular = [j for j in names if robot.joints[j].type == "revolute"]  # continuous joints may wrap past 2 pi
    keep = list(inputs.contacts) if inputs.contacts else []
    log = data.read_joints(inputs.joints, names, angular=angular, keep=keep)
    poses = data.read_poses(inputs.poses)
    wd = pairs.walking_pairs(log, poses, support_model.chains["left"], support_model.chains["right"],
                             epsilon_m=inputs.epsilon_m, strategy=inputs.strategy, max_span_s=inputs.max_span_s,
                             interpolation=inputs.interpolation, bandwidth_s=inputs.bandwidth_s,
                             clock_offset_s=inputs.clock_offset_s, contacts=inputs.contacts,
                             contact_threshold=inputs.contact_threshold, min_phase_s=inputs.min_phase_s,
                             margin_s=inputs.margin_s)
    n = len(wd.pairs)
    if n < MIN_PAIRS:
        raise InputError(f"{inputs.poses}: only {n} single-support pair(s) (left {wd.summary['pairs']['left']}, "
                         f"right {wd.summary['pairs']['right']}); need at least {MIN_PAIRS}: check --epsilon "
                         f"({inputs.epsilon_m} m), the foot links and --clock-offset, or record a longer walk")
    obs = pairs.observations(wd, model, inputs.odometry)
    return Prepared(inputs, robot, model, support_model, wd, obs, log)


@dataclass(frozen=True, eq=False)
class ClockOffset:
    """An estimated camera clock lag behind the joint clock, its std, and the profile it was read from."""

    offset_s: float
    std_s: float
    profile: pd.DataFrame  # offset_s, cost: the calibrated cost at each offset tried


def _resynchronised(prep: Prepared, offset_s: float, rows: np.ndarray) -> pairs.WalkingData:
    """The prepared pairs (rows of them) with the joint angles interpolated again at ``offset_s``."""
    df = prep.walking.pairs.iloc[rows].copy()
    for end in ("a", "b"):
        q = sync.at_times(prep.joints, df[f"t_{end}_s"].to_numpy() + offset_s, prep.inputs.interpolation,
                          prep.inputs.bandwidth_s)
        for k, j in enumerate(prep.joints.joint_names):
            df[f"q_{end}.{j}"] = q[:, k]
    return replace(prep.walking, pairs=df)


def estimate_clock_offset(prep: Prepared, settings: solve.Settings, search_s: float = 0.2,
                          progress: Callable[[str], None] | None = None) -> ClockOffset:
    """The camera clock's lag that best explains the walk, within ``search_s`` of the prepared offset.

    The support phases and pairs of the prepared offset are kept fixed; at each offset tried the joint angles
    are interpolated again at the shifted camera times and the link twists fitted again (Gauss-Newton), so the
    profile ``cost(offset)`` is the calibration's own cost with the kinematics free: a ~10 ms grid, then
    Brent's method around its minimum. The std is ``s / sqrt(cost'')`` with s the residuals' noise scale (the
    profile's curvature is the offset's information with the twists eliminated). A wrong offset biases every twist; the estimate
    needs the joints to move fast enough at the camera times (any walk does).
    """
    import scipy.optimize

    if prep.joints is None:
        raise InputError("estimating the clock offset needs the joint log: prepare the inputs with calibrate.prepare")
    base = prep.inputs.clock_offset_s
    t = prep.joints.time_s
    df = prep.walking.pairs
    rows = np.flatnonzero(((df.t_a_s + base - search_s) >= t[0]).to_numpy()
                          & ((df.t_b_s + base + search_s) <= t[-1]).to_numpy())
    if rows.size < MIN_PAIRS:
        raise InputError(f"{prep.inputs.poses}: only {rows.size} pairs lie {search_s} s inside the joint log; "
                         "record a longer log or narrow the clock offset search")
    fit = replace(settings, solver="gn", bounds=None, adaptive_noise=False)
    fits: dict[float, solve.Result] = {}

    def cost(delta: float) -> float:
        if delta not in fits:
            wd = _resynchronised(prep, base + delta, rows)
            fits[delta] = solve.calibrate(prep.model, pairs.observations(wd, prep.model, prep.inputs.odometry), fit)
        return fits[delta].cost_final

    say = progress or (lambda _m: None)
    say(f"clock offset: searching {base - search_s:+.3f} .. {base + search_s:+.3f} s on {rows.size} pairs")
    grid = np.linspace(-search_s, search_s, max(5, int(round(2 * search_s / 0.01)) + 1))  # ~10 ms apart
    costs = np.array([cost(float(d)) for d in grid])
    k = int(np.argmin(costs))
    if k in (0, grid.size - 1):
        raise InputError(f"clock offset: the best fit lies at the edge of the search ({base + grid[k]:+.3f} s); "
                         "give --clock-offset near the camera's lag and search again, or check the logs")
    best = scipy.optimize.minimize_scalar(cost, bounds=(grid[k - 1], grid[k + 1]), method="bounded",
                                          options={"xatol": 1e-6})
    d, h = float(best.x), 1e-3
    curvature = (cost(d + h) - 2 * cost(d) + cost(d - h)) / h**2
    if not curvature > 0:
        raise InputError(f"clock offset: the calibrated cost does not rise around {base + d:+.4f} s, so the walk "
                         "does not determine the camera's lag; give --clock-offset in seconds")
    # the residuals' own noise scale: reduced chi-square at the optimum (6 rows per pair)
    dof = max(6 * rows.size - fits[d].identifiability.rank - 1, 1)
    std = float(np.sqrt(2 * fits[d].cost_final / dof)) / float(np.sqrt(curvature))
    profile = pd.DataFrame(sorted((k, f.cost_final) for k, f in fits.items()), columns=["offset_s", "cost"])
    profile["offset_s"] += base
    return ClockOffset(base + d, std, profile)


def parameter_table(model: Model, result: solve.Result, actual: np.ndarray | None = None) -> pd.DataFrame:
    df = pd.DataFrame({
        "name": list(model.param_names),
        "joint": np.repeat(model.blocks, 6),
        "component": list(COMPONENTS) * len(model.blocks),
        "unit": list(COMPONENT_UNITS) * len(model.blocks),
        "nominal": model.nominal,
        "calibrated": result.params,
        "std": result.std,
        "identifiable": result.identifiability.identifiable.astype(bool),
    })
    if actual is not None:
        df["actual"] = actual
    return df


def pairs_table(prep: Prepared, result: solve.Result) -> pd.DataFrame:
    df = prep.walking.pairs.copy()
    for label, p in (("nominal", prep.model.nominal), ("calibrated", result.params)):
        pos = np.zeros(len(df))
        rot = np.zeros(len(df))
        for foot, chain in prep.model.chains.items():
            m = (df.foot == foot).to_numpy()
            qa, qb, dg = pairs.arrays(df[m], chain.joint_names)
            e = evaluate.pair_errors(chain, qa, qb, dg, p)
            pos[m], rot[m] = e
        df[f"err_pos_mm_{label}"] = pos
        df[f"err_rot_mrad_{label}"] = rot
    order = np.concatenate([np.flatnonzero((df.foot == f).to_numpy()) for f in prep.observations.pairs])
    w = np.ones(len(df))
    w[order] = result.pair_weights
    df["robust_weight"] = w
    return df


def _rms(x):
    return float(np.sqrt(np.mean(np.asarray(x) ** 2))) if len(x) else float("nan")


def summary(prep: Prepared, result: solve.Result, pairs_df: pd.DataFrame, settings: solve.Settings,
            wall_s: float) -> dict:
    ident = result.identifiability
    pairs_df = pairs_df[pairs_df.frame_a != pairs_df.frame_b]  # an anchored phase's first frame with itself
    return {
        "pairs": prep.walking.summary["pairs"],
        "data": prep.walking.summary,
        "parameters": len(prep.model.param_names),
        "rank": ident.rank,
        "structural_rank": ident.structural_rank,
        "condition_number": ident.condition_number,
        "unidentifiable_directions": [d["label"] for d in ident.null_directions],
        "unidentifiable_structural": sum(d["kind"] == "structural" for d in ident.null_directions),
        "unidentifiable_weak": sum(d["kind"] == "weak" for d in ident.null_directions),
        "rms_err_pos_mm_before": _rms(pairs_df.err_pos_mm_nominal),
        "rms_err_pos_mm_after": _rms(pairs_df.err_pos_mm_calibrated),
        "rms_err_rot_mrad_before": _rms(pairs_df.err_rot_mrad_nominal),
        "rms_err_rot_mrad_after": _rms(pairs_df.err_rot_mrad_calibrated),
        "cost_before": result.cost_initial,
        "cost_after": result.cost_final,
        "sigma_scale": result.sigma_scale,
        "solver": settings.solver,
        "solver_status": result.status,
        "iterations": result.iterations,
        "settings": asdict(settings),
        "solve_time_s": result.wall_time_s,
        "wall_time_s": wall_s,
    }


def write_results(out: Path, prep: Prepared, result: solve.Result, settings: solve.Settings, wall_s: float,
                  actual: np.ndarray | None = None, extra_summary: dict | None = None,
                  clock: ClockOffset | None = None) -> dict:
    out.mkdir(parents=True, exist_ok=True)
    pdf = pairs_table(prep, result)
    summ = summary(prep, result, pdf, settings, wall_s)
    summ["inputs"] = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(prep.inputs).items()}
    summ["clock_offset"] = {"offset_s": prep.inputs.clock_offset_s, "estimated": clock is not None,
                            "std_s": clock.std_s if clock is not None else None}
    summ.update(extra_summary or {})
    sv = pd.DataFrame({"index": np.arange(result.identifiability.singular_values.size),
                       "singular_value": result.identifiability.singular_values})
    files.write_parquet(out / "parameters.parquet", parameter_table(prep.model, result, actual))
    files.write_parquet(out / "pairs.parquet", pdf)
    files.write_parquet(out / "history.parquet", result.history)
    files.write_parquet(out / "frames.parquet", prep.walking.frames)
    files.write_parquet(out / "singular_values.parquet", sv)
    if clock is not None:
        files.write_parquet(out / "clock_offset.parquet", clock.profile)
    else:  # a profile from an earlier run in this folder would not describe this one
        (out / "clock_offset.parquet").unlink(missing_ok=True)
    files.write_text(out / "summary.json", json.dumps(summ, indent=1, default=_json_default))
    urdf.export(prep.model, result.params, out / "calibrated.urdf")  # last: only a complete, successful fit
    return summ


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if isinstance(o, (np.ndarray,)):
        return o.tolist()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(type(o).__name__)


def run(inputs: Inputs, settings: solve.Settings, out: str | os.PathLike,
        progress: Callable[[str], None] | None = None) -> dict:
    """Prepare, solve and write; returns the summary."""
    t0 = time.perf_counter()
    say = progress or (lambda _msg: None)
    say(f"reading {inputs.urdf.name}, {inputs.joints.name}, {inputs.poses.name}")
    note = PAIRS_NOTES.get((inputs.strategy, inputs.odometry))
    if note:
        say(f"note: {note}")
    prep = prepare(inputs)
    say(f"{prep.walking.summary['pairs']['left']} left / {prep.walking.summary['pairs']['right']} right pairs; "
        "building the residual functions (first run of a robot takes a few seconds)")
    clock = None
    if inputs.clock_offset_search_s is not None:
        clock = estimate_clock_offset(prep, settings, inputs.clock_offset_search_s, say)
        say(f"clock offset: camera lags {clock.offset_s * 1e3:.2f} +- {clock.std_s * 1e3:.2f} ms; pairs again there")
        prep = prepare(replace(inputs, clock_offset_s=clock.offset_s))  # support and pairs at that offset
    result = solve.calibrate(prep.model, prep.observations, settings, progress=say)
    check_result(result)
    return write_results(Path(out), prep, result, settings, time.perf_counter() - t0, clock=clock)


def check_result(result: solve.Result) -> None:
    if result.status == "stalled" and not result.cost_final < result.cost_initial:
        raise SolveError(f"the {result.solver} solver stalled without reducing the cost "
                         f"({result.cost_initial:.6g}); try --solver lm or ipopt, or check the data")
