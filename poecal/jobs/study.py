"""Systematic studies: a declarative grid of seeded trials (simulate -> calibrate -> evaluate), one Parquet row
per trial.

A study file (TOML) has a ``[study]`` table (``name``, ``description``, ``seeds``, optional ``seed``), a
``[fixed]`` table of factor values and a ``[grid]`` table of factor lists; the trials are the full factorial
of the grid, times the seeds (several ``[[grid]]`` tables: the union of their factorials). Factors (defaults in :data:`DEFAULTS`):

- robot and walk: ``robot`` (folder with robot.json), ``pattern``, ``radius_m``, ``duration_s``,
  ``step_length_m``, ``tilt_rad``, ``actual`` (``table`` or ``random``);
- measurement: ``noise`` (preset), ``noise_level`` (multiplies every noise std of the preset),
  ``outlier_fraction``, ``clock_offset_s``;
- calibration: ``pairs``, ``max_span_s``, ``solver``, ``loss``, ``bounds_mm``/``bounds_mrad``,
  ``estimator`` (``evidence``: the prior's scale chosen by the data, ``prior``: fixed at
  ``prior_mm``/``prior_mrad``, ``truncate``: at ``max_std_mm``), ``prior_groups``.

Results go to a folder as one file per finished trial (``trial-<id>.parquet``, written atomically; ``id`` is a
hash of the trial's factors and seed): a rerun skips finished trials, a killed run loses at most the trials
in flight, and ``pandas.read_parquet(folder)`` reads the whole table. Columns are documented in
``studies/README.md``.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import os
import shutil
import time
import traceback
from dataclasses import replace
from pathlib import Path
from typing import Iterable

import numpy as np

from .. import datasets, files, options
from .. import simulate as sim_mod
from ..errors import InputError, PoecalError, option
from ..estimation import evaluate, solve
from ..geometry.robot import Robot
from ..walking import pairs
from ..estimation import clock
from ..estimation.pipeline import prepare_logs

__all__ = ["DEFAULTS", "CHOICES", "STUDY_KEYS", "MAX_TRIALS", "TIMING_COLUMNS", "load", "trials", "trial_id",
           "COVERAGE_PAIRS", "run_trial", "pending", "STUDY_FILE", "spec_digest", "claim", "run", "read", "METRICS",
           "varying_factors", "summarize", "format_table", "PRINTED", "printed_table"]

DEFAULTS = {
    "robot": "dyros_jet",  # a shipped robot, or a folder with robot.json
    "pattern": "circle",
    "radius_m": 1.0,
    "duration_s": 15.0,
    "step_length_m": 0.12,
    "tilt_rad": 0.0,
    "actual": "table",
    "noise": "paper",
    "noise_level": 1.0,
    "outlier_fraction": 0.0,
    "clock_offset_s": 0.0,
    "clock_offset_mode": "known",  # known: the lag is given; zero: ignored; auto: estimated (--clock-offset auto)
    "pairs": "consecutive",
    "max_span_s": 0.5,
    "odometry": "auto",  # increment or pose; auto: pose for the keyframe noise preset, else increment
    "solver": "gn",
    "loss": "l2",
    "bounds_mm": 0.0,
    "bounds_mrad": 0.0,
    "estimator": "evidence",  # evidence (the default): the prior's scale chosen by the data; prior; truncate
    "prior_groups": "tied",
    "prior_mm": 0.0,  # estimator prior: the fixed std
    "prior_mrad": 0.0,  # 0: twice prior_mm (rotations at the 0.5 m lever)
    "max_std_mm": 3.0,  # estimator truncate: the threshold
}
#: The values a factor may take beyond its default's type.
CHOICES = {
    "pattern": options.PATTERNS, "actual": ("table", "random"), "noise": options.NOISE_PRESETS,
    "clock_offset_mode": ("known", "zero", "auto"), "pairs": options.STRATEGIES,
    "odometry": ("auto",) + options.ODOMETRY, "solver": options.SOLVERS, "loss": options.LOSSES,
    "estimator": options.ESTIMATORS, "prior_groups": options.PRIOR_GROUPS,
}
STUDY_KEYS = ("name", "description", "seeds", "seed")
#: A study expands to at most this many trials (a bigger grid is an error before anything is allocated).
MAX_TRIALS = 100_000
#: Result columns that depend on the machine's speed, not on the trial.
TIMING_COLUMNS = ("wall_time_s", "solve_time_s")


def _closest(name: str, names: Iterable[str]) -> str:
    close = difflib.get_close_matches(name, list(names), n=2, cutoff=0.6)
    return f" (did you mean {' or '.join(repr(c) for c in close)}?)" if close else ""


def _check_value(path: Path, where: str, factor: str, value) -> None:
    default = DEFAULTS[factor]
    if isinstance(default, str):
        ok = isinstance(value, str)
        if ok and factor in CHOICES and value not in CHOICES[factor]:
            raise InputError(f"{path}: {where} {factor} = {value!r}; use one of {', '.join(CHOICES[factor])}")
    else:
        ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
        if ok and value < 0 and factor not in ("clock_offset_s",):
            raise InputError(f"{path}: {where} {factor} = {value!r}; it must not be negative")
    if not ok:
        kind = "a string" if isinstance(default, str) else "a finite number"
        raise InputError(f"{path}: {where} {factor} = {value!r}; it must be {kind}")


def load(path: str | os.PathLike) -> dict:
    """Read and check a study file; returns ``{"name", "description", "seeds", "seed", "fixed", "grids"}``.

    The schema is strict: unknown tables or keys are errors naming the closest known one, every value is
    checked against its factor's type and choices, and the size of the grid is bounded before it is expanded.
    """
    try:
        import tomllib
    except ModuleNotFoundError:  # Python 3.10
        import tomli as tomllib

    path = Path(path)
    files.check_regular(path, "study (TOML)")
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give a study file (TOML), e.g. studies/noise.toml")
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{path}: study file not found") from None
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not UTF-8 text at byte {e.start}; save the study file as UTF-8") from None
    except OSError as e:
        raise InputError(f"{path}: cannot read the study file ({e.strerror})") from None
    except tomllib.TOMLDecodeError as e:
        raise InputError(f"{path}: invalid TOML ({e})") from None
    for k in doc:
        if k not in ("study", "fixed", "grid"):
            raise InputError(f"{path}: unknown table [{k}]{_closest(k, ('study', 'fixed', 'grid'))}; a study has "
                             "[study], [fixed] and [grid]")
    study, fixed, grids = doc.get("study", {}), doc.get("fixed", {}), doc.get("grid", {})
    grids = grids if isinstance(grids, list) else [grids]  # [grid], or several [[grid]] tables (a union)
    for name, table in (("study", study), ("fixed", fixed)):
        if not isinstance(table, dict):
            raise InputError(f"{path}: [{name}] must be a table")
    for k in study:
        if k not in STUDY_KEYS:
            raise InputError(f"{path}: unknown key {k!r} in [study]{_closest(k, STUDY_KEYS)}; keys are "
                             f"{', '.join(STUDY_KEYS)}")
    for k, v in fixed.items():
        if k not in DEFAULTS:
            raise InputError(f"{path}: unknown factor {k!r} in [fixed]{_closest(k, DEFAULTS)}")
        _check_value(path, "[fixed]", k, v)
    seeds, seed = study.get("seeds", 1), study.get("seed", 1)
    for k, v in (("seeds", seeds), ("seed", seed)):
        if not isinstance(v, int) or isinstance(v, bool) or v < (1 if k == "seeds" else 0):
            raise InputError(f"{path}: [study] {k} = {v!r}; it must be a {'positive' if k == 'seeds' else 'non-negative'} "
                             "whole number")
    if seeds > 1000:
        raise InputError(f"{path}: [study] seeds = {seeds}; at most 1000 seeds per study (seed * 1000 + k)")
    total = 0
    for grid in grids:
        if not isinstance(grid, dict):
            raise InputError(f"{path}: [grid] must be a table of factor lists")
        size = seeds
        for k, v in grid.items():
            if k not in DEFAULTS:
                raise InputError(f"{path}: unknown factor {k!r} in [grid]{_closest(k, DEFAULTS)}")
            if not isinstance(v, list) or not v:
                raise InputError(f"{path}: [grid] {k} must be a non-empty list of values")
            for x in v:
                _check_value(path, "[grid]", k, x)
            size *= len(v)
        both = sorted(set(fixed) & set(grid))
        if both:
            raise InputError(f"{path}: factor(s) {both} are both fixed and in the grid; keep one")
        total += size
        if total > MAX_TRIALS:
            raise InputError(f"{path}: the study has more than {MAX_TRIALS} trials; split it or use fewer seeds")
    return {"name": str(study.get("name", path.stem)), "description": str(study.get("description", "")),
            "seeds": seeds, "seed": seed, "fixed": fixed, "grids": grids, "path": str(path)}


def trials(spec: dict) -> list[dict]:
    """All trials of a study: factor values (defaults, then fixed, then the grid point) and a seed; with
    several grids, their union (a trial in two grids runs once)."""
    out, seen = [], set()
    for grid in spec["grids"]:
        keys = list(grid)
        for values in itertools.product(*[grid[k] for k in keys]):
            for s in range(spec["seeds"]):
                factors = {**DEFAULTS, **spec["fixed"], **dict(zip(keys, values))}
                factors["seed"] = spec["seed"] * 1000 + s
                factors["trial_id"] = trial_id(factors)
                if factors["trial_id"] not in seen:
                    seen.add(factors["trial_id"])
                    out.append(factors)
    return out


def trial_id(factors: dict) -> str:
    key = json.dumps({k: factors[k] for k in sorted(factors) if k != "trial_id"}, sort_keys=True)
    return hashlib.sha1(key.encode()).hexdigest()[:16]


# ----------------------------------------------------------------------------------------------------------------
# one trial


def _robot(name: str) -> Robot:
    return Robot.load(datasets.robot_spec(name))


def _noise(f: dict) -> sim_mod.Noise:
    n = sim_mod.Noise.preset(f["noise"])
    k = float(f["noise_level"])
    return replace(n, increment_rot=n.increment_rot * k, increment_trans=n.increment_trans * k,
                   pose_rot_std=n.pose_rot_std * k, pose_trans_std=n.pose_trans_std * k,
                   outlier_fraction=float(f["outlier_fraction"]), clock_offset_s=float(f["clock_offset_s"]))


def _noise_std(noise: sim_mod.Noise, anchored: bool = False) -> tuple[float, float]:
    """Per-component std of a pair's residual for the noise model (rot rad, trans m), for the weighting: a
    pair sees two poses' noise, an anchored frame one."""
    if noise.increment == "uniform":
        rot, trans = noise.increment_rot / np.sqrt(3), noise.increment_trans / np.sqrt(3)
    else:
        rot, trans = noise.increment_rot, noise.increment_trans
    poses = 1.0 if anchored else np.sqrt(2)
    rot = np.hypot(rot, poses * noise.pose_rot_std)
    trans = np.hypot(trans, poses * noise.pose_trans_std)
    return (float(rot) if rot > 0 else 1e-6), (float(trans) if trans > 0 else 1e-6)


def _observations(sim: sim_mod.Simulation, options: pairs.PairOptions) -> tuple[solve.Observations, dict]:
    """The walking pipeline on the simulated logs, in memory."""
    prep = prepare_logs(sim.robot, sim.joint_log(), sim.pose_log(), options)
    return prep.observations, prep.walking.summary


def _estimated_lag_observations(sim: sim_mod.Simulation, options: pairs.PairOptions,
                                settings: solve.Settings) -> tuple[solve.Observations, dict, dict]:
    """What ``poecal calibrate --clock-offset auto`` does: estimate the lag, then pair again there."""
    joints, poses = sim.joint_log(), sim.pose_log()
    est = clock.estimate_clock_offset(prepare_logs(sim.robot, joints, poses, options), settings)
    prep = prepare_logs(sim.robot, joints, poses, replace(options, clock_offset_s=est.offset_s))
    return prep.observations, prep.walking.summary, {"clock_offset_est_s": est.offset_s,
                                                     "clock_offset_std_s": est.std_s}


#: Pairs per foot on which the predicted std is checked (a subsample of the held-out walk's pairs).
COVERAGE_PAIRS = 600


def _evaluate(robot, params, cov, sim_train, sim_held, obs) -> dict:
    """Errors against the truth: training pairs, every within-phase pair of the held-out walk, random pairs of
    configurations; and how often the error lies within 2 predicted std (per position component)."""
    pos_tr = {"nominal": [], "calibrated": []}
    for foot, (qa, qb, dg) in obs.pairs.items():
        chain = robot.model.chains[foot]
        for k, p in (("nominal", robot.model.nominal), ("calibrated", params)):
            pos_tr[k].append(evaluate.pair_errors(chain, qa, qb, dg, p)[0])
    held = {"nominal": [], "calibrated": [], "rot_nominal": [], "rot_calibrated": []}
    cover = {"heldout": [], "random": []}
    pred_std = []
    for k_foot, foot in enumerate(("left", "right")):
        chain = robot.model.chains[foot]
        cols = [robot.joint_names.index(j) for j in chain.joint_names]
        idx = evaluate.within_phase_pairs(sim_held.stance, sim_held.camera_time_s, foot)
        qa, qb = sim_held.truth_q[idx[:, 0]][:, cols], sim_held.truth_q[idx[:, 1]][:, cols]
        for k, p in (("nominal", robot.model.nominal), ("calibrated", params)):
            pos, rot = evaluate.model_errors(chain, qa, qb, p, sim_held.actual)
            held[k].append(pos)
            held[f"rot_{k}"].append(rot)
        sub = np.linspace(0, len(qa) - 1, min(COVERAGE_PAIRS, len(qa))).astype(int)
        c, sd = evaluate.coverage(chain, qa[sub], qb[sub], params, cov, sim_held.actual)
        cover["heldout"].append(c)
        pred_std.append(sd)
        lim = robot.limits(chain.joint_names)
        ra, rb = (evaluate.random_configurations(lim, 300, 100 + 2 * k_foot + i) for i in (0, 1))
        cover["random"].append(evaluate.coverage(chain, ra, rb, params, cov, sim_train.actual)[0])
    rnd = {k: evaluate.random_configuration_errors(robot, p, sim_train.actual, n=300, seed=100)
           for k, p in (("nominal", robot.model.nominal), ("calibrated", params))}
    cat = {k: np.concatenate(v) for k, v in held.items()}
    return {
        "train_err_pos_mm_nominal": float(np.concatenate(pos_tr["nominal"]).mean()),
        "train_err_pos_mm_calibrated": float(np.concatenate(pos_tr["calibrated"]).mean()),
        "heldout_err_pos_mm_nominal": float(cat["nominal"].mean()),
        "heldout_err_pos_mm_calibrated": float(cat["calibrated"].mean()),
        "heldout_err_rot_mrad_nominal": float(cat["rot_nominal"].mean()),
        "heldout_err_rot_mrad_calibrated": float(cat["rot_calibrated"].mean()),
        "heldout_pred_std_pos_mm": float(np.concatenate(pred_std).mean()),
        # share of position-error components within 2 predicted std (95.4 % for a right Gaussian std)
        "heldout_within_2std": float(np.mean(cover["heldout"])),
        "random_within_2std": float(np.mean(cover["random"])),
        "random_err_pos_mm_nominal": float(rnd["nominal"].mean()),
        "random_err_pos_mm_calibrated": float(rnd["calibrated"].mean()),
    }


def run_trial(factors: dict) -> dict:
    """Simulate, calibrate and evaluate one trial; never raises: failures become a row with ``status``."""
    t0 = time.perf_counter()
    row = dict(factors)
    try:
        robot = _robot(factors["robot"])
        gait = sim_mod.Gait(pattern=factors["pattern"], radius_m=float(factors["radius_m"]),
                            duration_s=float(factors["duration_s"]), step_length_m=float(factors["step_length_m"]),
                            tilt_rad=float(factors["tilt_rad"]))
        noise = _noise(factors)
        seed = int(factors["seed"])
        actual = robot.actual_parameters() if factors["actual"] == "table" else sim_mod.random_actual(robot.model,
                                                                                                       seed)
        sim = sim_mod.simulate(robot, gait, noise, seed, actual)
        held = sim_mod.simulate(robot, gait, sim_mod.Noise(), seed + 500, actual)
        odometry = factors["odometry"]
        if odometry == "auto":
            odometry = "pose" if factors["noise"] == "keyframe" else "increment"
        rot, trans = _noise_std(noise, factors["pairs"] == "anchored")
        bounds = (factors["bounds_mm"] * 1e-3, factors["bounds_mrad"] * 1e-3) if factors["bounds_mm"] > 0 else None
        estimator = factors["estimator"]
        prior_mrad = factors["prior_mrad"] or 2 * factors["prior_mm"]  # 0: rotations at the 0.5 m lever
        prior = (factors["prior_mm"] * 1e-3, prior_mrad * 1e-3) if factors["prior_mm"] > 0 else None
        if estimator == "prior" and prior is None:
            raise InputError("estimator 'prior' needs prior_mm and prior_mrad")
        settings = solve.Settings(solver=factors["solver"], sigma_rot_rad=rot, sigma_trans_m=trans, bounds=bounds,
                                  prior=prior if estimator != "evidence" else None, loss=factors["loss"],
                                  max_std=float(factors["max_std_mm"]) * 1e-3 if estimator == "truncate" else None,
                                  prior_groups=factors["prior_groups"])
        mode = factors["clock_offset_mode"]
        lag = {"clock_offset_est_s": float("nan"), "clock_offset_std_s": float("nan")}  # set by mode auto
        options = pairs.PairOptions(strategy=factors["pairs"], max_span_s=float(factors["max_span_s"]),
                                    odometry=odometry,
                                    clock_offset_s=noise.clock_offset_s if mode == "known" else 0.0)
        if mode == "auto":
            obs, data_summary, lag = _estimated_lag_observations(sim, options, settings)
        elif mode in ("known", "zero"):
            obs, data_summary = _observations(sim, options)
        else:
            raise InputError(f"clock_offset_mode {mode!r}: use known, zero or auto")
        lag["clock_offset_err_s"] = lag["clock_offset_est_s"] - float(factors["clock_offset_s"])
        row.update(lag)
        res = solve.fit(robot.model, obs, settings)
        ident = res.identifiability
        row.update({
            "status": res.status,
            "error": "",
            "pairs_left": data_summary["pairs"]["left"],
            "pairs_right": data_summary["pairs"]["right"],
            "rank": ident.rank,
            "prior_std_mm": float(res.extra["prior_std"].get("metre_equivalent", res.extra["prior_std"].get(
                "translation", float("nan")))) * 1e3 if "prior_std" in res.extra and factors["prior_groups"] != "joint"
            else float("nan"),
            "noise_scale": res.sigma_scale,
            "structural_rank": ident.structural_rank,
            "condition_number": ident.condition_number,
            "unidentified_weak": int(ident.structural_rank - ident.rank),
            "null_directions": json.dumps([d["label"] for d in ident.null_directions if d["kind"] == "weak"]),
            "iterations": res.iterations,
            "sigma_scale": res.sigma_scale,
            "solve_time_s": res.wall_time_s,
            "joint_range_min_rad": float(min(sim.joint_ranges().values())),
        })
        row.update(_evaluate(robot, res.params, res.covariance, sim, held, obs))
    except PoecalError as e:
        row.update({"status": "failed", "error": f"{type(e).__name__}: {e}"})
    except Exception as e:  # a bug must not kill a long study; the row says what happened
        row.update({"status": "failed", "error": f"{type(e).__name__}: {e} | "
                                                  f"{traceback.format_exc(limit=3).splitlines()[-1]}"})
    row["wall_time_s"] = time.perf_counter() - t0
    return row


def _run_trial_in_worker(factors: dict) -> dict:
    return run_trial(factors)


def _watch_parent(parent_pid: int) -> None:
    """In a worker: exit as soon as the process that started it is gone (killed), instead of computing on."""
    import threading

    def watch():
        while True:
            if os.getppid() != parent_pid:
                os._exit(1)
            time.sleep(0.5)

    threading.Thread(target=watch, daemon=True, name="poecal-parent-watch").start()


# ----------------------------------------------------------------------------------------------------------------
# running a study


def _part_path(out: Path, tid: str) -> Path:
    return out / f"trial-{tid}.parquet"


def _write_row(out: Path, row: dict) -> None:
    files.write_table(_part_path(out, row["trial_id"]), {k: [v] for k, v in row.items()})


def pending(spec: dict, out: Path) -> list[dict]:
    return [t for t in trials(spec) if not _part_path(out, t["trial_id"]).exists()]


STUDY_FILE = "_study.json"  # names starting with "_" are skipped by pyarrow: read_parquet(out) reads the trials


def spec_digest(spec: dict) -> str:
    """SHA-256 of a study definition as it expands (key order and formatting of the file do not count)."""
    return hashlib.sha256(json.dumps(spec, sort_keys=True, default=str).encode()).hexdigest()


def claim(spec: dict, out: str | os.PathLike, fresh: bool = False) -> Path:
    """The results folder ``out`` for ``spec``: a new folder, or one holding this same definition's trials. A
    folder of another definition (an edited grid, another study) is refused, or with ``fresh`` emptied of its
    trials, so that one folder never mixes the rows of two definitions."""
    out = Path(out)
    if out.is_symlink() and not out.exists():
        raise InputError(f"{out}: is a symbolic link to {os.readlink(out)}, which does not exist; give a folder")
    if out.exists() and not out.is_dir():
        raise InputError(f"{out}: is a file, not a folder; give a new folder or one of this study's results")
    digest = spec_digest(spec)
    meta = out / STUDY_FILE
    parts = sorted(out.glob("trial-*.parquet")) if out.is_dir() else []
    if meta.is_file() or parts:
        try:
            old = json.loads(meta.read_text(encoding="utf-8")) if meta.is_file() else None
        except (ValueError, OSError):
            old = None
        old_digest = (old.get("digest") if isinstance(old, dict) and "digest" in old
                      else spec_digest(old) if isinstance(old, dict) else None)
        if old_digest != digest:
            if not fresh:
                what = (f"study {old.get('spec', old).get('name')!r}" if isinstance(old, dict) else
                        "trials of an unknown study")
                raise InputError(f"{out}: holds {len(parts)} trial(s) of another definition ({what}); its rows "
                                 f"would mix with these: give another {option('out')}, or {option('fresh')} to "
                                 "remove them and start again")
            for p in parts:
                p.unlink()
            shutil.rmtree(out / "_summary", ignore_errors=True)
    out.mkdir(parents=True, exist_ok=True)
    files.write_text(meta, json.dumps({"digest": digest, "spec": spec}, indent=1, default=str))
    return out


def run(spec: dict, out: str | os.PathLike, workers: int = 1, scheduler: str | None = None,
        progress: bool = True, client=None, fresh: bool = False) -> int:
    """Run the study's unfinished trials into ``out`` (see :func:`claim`); returns how many ran now."""
    out = claim(spec, out, fresh)
    todo = pending(spec, out)
    total = len(trials(spec))
    bar = _progress(total, total - len(todo), spec["name"]) if progress else None
    try:
        for row in _execute(todo, workers, scheduler, client):
            _write_row(out, row)
            if bar is not None:
                bar.update(1)
    finally:
        if bar is not None:
            bar.close()
    return len(todo)


def _progress(total: int, done: int, name: str):
    from tqdm import tqdm

    return tqdm(total=total, initial=done, desc=f"study {name}", unit="trial", dynamic_ncols=True)


def _execute(todo: list[dict], workers: int, scheduler: str | None, client) -> Iterable[dict]:
    if not todo:
        return
    if client is not None or scheduler:
        yield from _execute_dask(todo, scheduler, client)
    elif workers <= 1:
        for f in todo:
            yield _run_trial_in_worker(f)
    else:
        import concurrent.futures as cf
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")  # CasADi and BLAS state are not fork-safe
        with cf.ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=_watch_parent,
                                    initargs=(os.getpid(),)) as pool:
            futures = [pool.submit(_run_trial_in_worker, f) for f in todo]
            for fut in cf.as_completed(futures):
                yield fut.result()


def _execute_dask(todo, scheduler, client):
    try:
        from dask.distributed import Client, as_completed
    except ImportError:
        raise InputError("--scheduler needs dask.distributed; pip install 'poecal[dask]'") from None
    own = client is None
    if own:
        try:
            client = Client(scheduler, timeout="10s")
        except (OSError, TimeoutError) as e:
            raise InputError(f"cannot reach the Dask scheduler {scheduler!r} ({e}); check the address") from None
    try:
        futures = client.map(_run_trial_in_worker, todo, pure=False)
        for fut in as_completed(futures):
            yield fut.result()
    finally:
        if own:
            client.close()


# ----------------------------------------------------------------------------------------------------------------
# reading and summarising


def read(out: str | os.PathLike):
    """All finished trials of a results folder as one pandas DataFrame."""
    import pandas as pd

    out = Path(out)
    parts = sorted(out.glob("trial-*.parquet"))
    if not parts:
        raise InputError(f"{out}: no trial results; run 'poecal study run STUDY.toml --out {out}' first")
    return pd.concat([pd.read_parquet(p) for p in parts], ignore_index=True)


METRICS = ("heldout_err_pos_mm_calibrated", "heldout_err_pos_mm_nominal", "heldout_pred_std_pos_mm",
           "heldout_within_2std", "random_err_pos_mm_calibrated", "random_err_pos_mm_nominal", "random_within_2std",
           "rank", "prior_std_mm", "noise_scale", "condition_number", "iterations", "solve_time_s")


def varying_factors(df) -> list[str]:
    return [f for f in DEFAULTS if f in df.columns and df[f].astype(str).nunique() > 1]


def summarize(out: str | os.PathLike, plot: bool = True):
    """Median and interquartile range of the metrics per combination of the varying factors; writes
    ``_summary/summary.csv`` and PNG plots ``_summary/effect_<factor>.png`` into the results folder."""
    import pandas as pd

    out = Path(out)
    df = read(out)
    dest = out / "_summary"
    ok = df[df.status != "failed"]
    factors = varying_factors(df) or ["robot"]
    metrics = [m for m in METRICS if m in ok.columns]
    g = ok.groupby(factors, dropna=False)[metrics]
    med = g.median().add_suffix("_median")
    q1, q3 = g.quantile(0.25), g.quantile(0.75)
    iqr = (q3 - q1).add_suffix("_iqr")
    table = pd.concat([g.size().rename("trials"), med, iqr], axis=1).reset_index()
    failed = df.groupby(factors, dropna=False).apply(lambda x: int((x.status == "failed").sum()),
                                                     include_groups=False).rename("failed").reset_index()
    table = table.merge(failed, on=factors, how="right") if len(table) else failed
    files.write_text(dest / "summary.csv", table.to_csv(index=False))
    if plot and len(ok):
        _plots(ok, factors, dest, out.name)
    return table


def _plots(df, factors: list[str], out: Path, name: str) -> None:
    from ..outputs.report import pyplot, save_png

    plt = pyplot()
    for f in factors:
        levels = sorted(df[f].unique(), key=lambda v: (isinstance(v, str), v))
        x = np.arange(len(levels))
        fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
        ax = axes[0]
        for col, label, color in (("heldout_err_pos_mm_nominal", "nominal", "#7f7f7f"),
                                  ("heldout_err_pos_mm_calibrated", "calibrated", "#2ca02c")):
            med = [df[df[f] == lv][col].median() for lv in levels]
            lo = [df[df[f] == lv][col].quantile(0.25) for lv in levels]
            hi = [df[df[f] == lv][col].quantile(0.75) for lv in levels]
            ax.plot(x, med, "o-", color=color, label=f"{label} (median, IQR)")
            ax.fill_between(x, lo, hi, color=color, alpha=0.2)
        pred = [df[df[f] == lv].heldout_pred_std_pos_mm.median() for lv in levels]
        ax.plot(x, pred, "--", color="#1f77b4", label="predicted std of the calibrated prediction")
        ax.set_xticks(x, [str(v) for v in levels])
        ax.set_xlabel(f)
        ax.set_ylabel("held-out relative position error [mm]")
        ax.legend(fontsize=7)
        ax = axes[1]
        ranks = [df[df[f] == lv]["rank"].median() for lv in levels]
        ax.bar(x, ranks, color="#2ca02c", label="identified")
        ax.bar(x, [df[df[f] == lv].structural_rank.median() - r for lv, r in zip(levels, ranks)], bottom=ranks,
               color="#ff7f0e", label="weakly excited")
        ax.set_xticks(x, [str(v) for v in levels])
        ax.set_xlabel(f)
        ax.set_ylabel("directions (median)")
        ax.legend(fontsize=7)
        fig.suptitle(f"{name}: effect of {f}")
        fig.tight_layout()
        save_png(fig, out / f"effect_{f}.png")
        plt.close(fig)


def format_table(table, columns: Iterable[str] | None = None) -> str:
    cols = list(columns) if columns else [c for c in table.columns if not c.endswith("_iqr")]
    return table[cols].to_string(index=False, float_format=lambda v: f"{v:.4g}")


#: The metrics ``poecal study summarize`` prints, and their short column names.
PRINTED = {
    "heldout_err_pos_mm_calibrated": "heldout_mm_cal", "heldout_err_pos_mm_nominal": "heldout_mm_nom",
    "heldout_pred_std_pos_mm": "heldout_pred_std_mm", "random_err_pos_mm_calibrated": "random_mm_cal",
    "random_err_pos_mm_nominal": "random_mm_nom", "rank": "rank", "condition_number": "condition_number",
    "solve_time_s": "solve_time_s",
}


def printed_table(table) -> str:
    """The summary table as ``poecal study summarize`` prints it: the factors, the trial counts and the
    medians of :data:`PRINTED` under short names."""
    factors = [c for c in table.columns if not c.endswith(("_median", "_iqr")) and c not in ("trials", "failed")]
    show = factors + ["trials", "failed"] + [f"{m}_median" for m in PRINTED if f"{m}_median" in table.columns]
    names = {f"{m}_median": short for m, short in PRINTED.items()}
    return format_table(table[show].rename(columns=names))

