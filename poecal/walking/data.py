"""Reading and validating walking logs: joint encoders and camera (visual/lidar odometry) poses.

Joint log: CSV or Parquet with a ``time`` column and one column per joint named as in the URDF (radians;
prismatic joints in metres). Camera poses: the TUM trajectory format (``timestamp tx ty tz qx qy qz qw``,
space separated, ``#`` comments; the pose of the camera link in the odometry's world frame), or CSV/Parquet
with those column names. Times are seconds unless ``time_unit`` says otherwise (``ms``, ``us``, ``ns``: ROS
stamps); a log whose sample spacing is implausible in seconds is refused with the unit it looks like.

Every problem is one :class:`~poecal.errors.InputError` naming the file, the row or column, and the fix.
Files are read with pyarrow (linear time, columns as numpy arrays, no copy through pandas).
"""

from __future__ import annotations

import csv
import difflib
import io
import os
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np

from .. import files
from ..errors import InputError, option
from ..geometry import lie
from ..geometry.chain import Mimic, mimic_expansion
from ..options import TIME_UNITS

__all__ = ["WrenchLog", "WRENCH_PREFIXES", "read_wrenches", "TUM_COLUMNS", "MIN_JOINT_SAMPLES", "MIN_CAMERA_FRAMES", "QUAT_NORM_TOLERANCE", "FROZEN_TOLERANCE",
           "JOINT_SPACING_S", "CAMERA_SPACING_S", "JointLog", "PoseLog", "read_columns", "to_seconds", "read_joints",
           "check_mimic_columns", "joints_from_columns", "read_poses", "poses_from_array", "write_tum", "POSE_COLUMNS",
           "Measurements", "read_measurements", "write_measurements"]

TUM_COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
MIN_JOINT_SAMPLES = 4  # a cubic interpolation needs four
MIN_CAMERA_FRAMES = 2
QUAT_NORM_TOLERANCE = 1e-3
#: A frozen joint whose logged value leaves its frozen value by more than this (rad or m) is moving.
FROZEN_TOLERANCE = 5e-3
#: Plausible median sample spacing in seconds: joint encoders 1 Hz .. 100 kHz, cameras 0.05 Hz .. 10 kHz.
JOINT_SPACING_S = (1e-5, 1.0)
CAMERA_SPACING_S = (1e-4, 20.0)


@dataclass(frozen=True, eq=False)
class JointLog:
    """Encoder samples: ``time_s`` (N,) strictly increasing, ``q`` (N, n) in the order of ``joint_names``."""

    path: Path
    time_s: np.ndarray
    joint_names: tuple[str, ...]
    q: np.ndarray
    ignored_columns: tuple[str, ...] = ()
    signals: Mapping[str, np.ndarray] = field(default_factory=dict)  # extra columns kept on request (contacts)

    def column(self, name: str) -> np.ndarray:
        return self.q[:, self.joint_names.index(name)]


@dataclass(frozen=True, eq=False)
class PoseLog:
    """Camera poses ``T_world_camera`` (N, 4, 4) at ``time_s`` (N,), strictly increasing."""

    path: Path
    time_s: np.ndarray
    T_world_camera: np.ndarray


@dataclass(frozen=True, eq=False)
class WrenchLog:
    """The floor's wrench on each sole, in the sole's frame at its origin: ``left`` and ``right`` (N, 6), force
    (N) then torque (N m), at ``time_s`` (N,) on the joint log's clock."""

    path: Path
    time_s: np.ndarray
    left: np.ndarray
    right: np.ndarray

    def at(self, foot: str, t_s: np.ndarray) -> np.ndarray:
        """(M, 6) ``foot``'s wrench at joint-clock times ``t_s``, linearly interpolated (held at the ends)."""
        w = self.left if foot == "left" else self.right
        return np.column_stack([np.interp(t_s, self.time_s, w[:, k]) for k in range(6)])


#: The column prefixes of each foot's wrench a file may use (poecal's simulator, a robot's own logs).
WRENCH_PREFIXES = {"left": ("left", "l_foot", "l_sole"), "right": ("right", "r_foot", "r_sole")}


def read_wrenches(path: str | os.PathLike, time_unit: str = "s") -> WrenchLog:
    """Read foot wrenches: ``time`` and per foot ``<foot>_f{x,y,z}_n``, ``<foot>_t{x,y,z}_nm`` (or ``m`` for the
    torque), ``<foot>`` one of :data:`WRENCH_PREFIXES` (``left``/``right``, ``l_foot``/``r_foot``, ...)."""
    path = Path(path)
    wanted = ["time"] + [f"{p}_{k}{a}_{u}" for ps in WRENCH_PREFIXES.values() for p in ps
                         for k, u in (("f", "n"), ("t", "nm"), ("m", "nm")) for a in "xyz"]
    cols, names, first_row = read_columns(path, "foot wrenches", wanted, required=["time"])
    out = {}
    for foot, prefixes in WRENCH_PREFIXES.items():
        for p in prefixes:
            t = "t" if f"{p}_tx_nm" in cols else "m"
            keys = [f"{p}_f{a}_n" for a in "xyz"] + [f"{p}_{t}{a}_nm" for a in "xyz"]
            if all(k in cols for k in keys):
                out[foot] = np.column_stack([cols[k] for k in keys])
                break
        else:
            raise InputError(f"{path}: no {foot} foot wrench columns; name them {prefixes[0]}_fx_n {prefixes[0]}_fy_n "
                             f"{prefixes[0]}_fz_n {prefixes[0]}_tx_nm {prefixes[0]}_ty_nm {prefixes[0]}_tz_nm (or "
                             f"{prefixes[1]}_...); columns are {list(names)[:8]}")
        bad = np.flatnonzero(~np.isfinite(out[foot]).all(1))
        if bad.size:
            raise InputError(f"{path}: NaN or inf in the {foot} foot wrench at data row {bad[0] + first_row}; drop "
                             "those rows")
    _check_times(path, cols["time"], "time", first_row)
    t = to_seconds(path, cols["time"], "time", time_unit, JOINT_SPACING_S, "foot wrench log")
    return WrenchLog(path, t, out["left"], out["right"])


# ----------------------------------------------------------------------------------------------------------------
# tables


def _suffix(path: Path) -> str:
    return path.suffix.lower()


def _exists(path: Path, what: str) -> None:
    files.check_regular(path, what)
    if not path.exists():
        raise InputError(f"{path}: {what} file not found; check the path")
    if path.is_dir():
        raise InputError(f"{path}: is a folder; give the {what} file")


def _leading_comments(lines: Iterable[str], blank: bool = False) -> int:
    """Number of leading ``lines`` that start with ``#`` (a CSV's before its header; with ``blank``, blank lines
    among them count too)."""
    n = 0
    for line in lines:
        if not (line.lstrip().startswith("#") or (blank and not line.strip())):
            break
        n += 1
    return n


def _first_bad_row(path: Path, k: int, skip: int) -> tuple[int, str]:
    """(file line, raw text) of the first value of the ``k``-th column that is not a number (slow path, errors
    only). The header is one line, as :func:`read_columns` reads it (a stray quote in it opens no field)."""
    with open(path, encoding="utf-8-sig", errors="replace", newline="") as f:
        for _ in range(skip + 1):
            f.readline()
        reader = csv.reader(f, skipinitialspace=True)
        for lineno, row in enumerate(reader, skip + 2):
            raw = row[k] if k < len(row) else ""
            try:
                float(raw)
            except ValueError:
                return lineno, raw
    return -1, ""


def read_columns(path: Path, what: str, wanted: Sequence[str], required: Sequence[str] = ()
                 ) -> tuple[dict[str, np.ndarray], list[str], int]:
    """The numeric columns ``wanted`` of a CSV or Parquet table that has them (float64 numpy arrays), all
    the table's column names, and the file line of the first data row (for messages).

    ``required`` columns must be present; the others of ``wanted`` are read when present.
    """
    _exists(path, what)
    suffix = _suffix(path)
    try:
        if suffix in (".parquet", ".pq"):
            import pyarrow.parquet as pq

            names = list(pq.read_schema(path).names)
            take = [c for c in wanted if c in names]
            table, first_row = pq.read_table(path, columns=take), 1
            skip = 0
        elif suffix in (".csv", ".txt", ""):
            import pyarrow as pa
            import pyarrow.csv as pcsv

            with open(path, encoding="utf-8-sig", errors="replace") as f:
                skip = _leading_comments(f)
            with open(path, encoding="utf-8-sig", errors="replace") as f:
                for _ in range(skip):
                    f.readline()
                header = f.readline()
            names = [c.strip() for c in next(csv.reader([header]), [])]
            take = [c for c in wanted if c in names]
            missing = [c for c in required if c not in names]
            if missing:
                return {}, names, skip + 2
            if len(set(names)) != len(names):
                dup = sorted({c for c in names if names.count(c) > 1})
                raise InputError(f"{path}: duplicate column names {dup[:5]}; make the header unique")
            table = pcsv.read_csv(
                path, read_options=pcsv.ReadOptions(skip_rows=skip + 1, column_names=names, encoding="utf8"),
                parse_options=pcsv.ParseOptions(newlines_in_values=False),
                convert_options=pcsv.ConvertOptions(include_columns=take, strings_can_be_null=True,
                                                    column_types={c: pa.float64() for c in take}))
            first_row = skip + 2
        else:
            raise InputError(f"{path}: unknown {what} format {suffix!r}; use .csv or .parquet")
    except InputError:
        raise
    except Exception as e:  # pyarrow's own errors: conversion, ragged rows, bad files
        msg = str(e).splitlines()[0] if str(e) else type(e).__name__
        if suffix not in (".parquet", ".pq") and "conversion error" in msg:
            col_no = msg.split("#", 1)[1].split(":", 1)[0] if "#" in msg else ""
            # pyarrow numbers the file's columns, not the ones read
            col = names[int(col_no)] if col_no.isdigit() and int(col_no) < len(names) else None
            if col is not None:
                line, raw = _first_bad_row(path, int(col_no), skip)
                bad = msg.split("invalid value", 1)[1].strip() if "invalid value" in msg else "a value"
                where = f"line {line} is {raw!r}" if line > 0 else f"holds {bad}"
                raise InputError(f"{path}: column {col!r} {where}, not a number; repair or drop that row") from None
        raise InputError(f"{path}: cannot parse the {what} ({msg[:160]}); check the file format") from None
    import pyarrow as pa

    out = {}
    for c in take:
        col = table.column(c)
        if not (pa.types.is_floating(col.type) or pa.types.is_integer(col.type) or pa.types.is_null(col.type)):
            raise InputError(f"{path}: column {c!r} is {col.type}, not numbers; it must hold numbers")
        out[c] = files.numpy_column(col.cast(pa.float64()) if pa.types.is_null(col.type) else col)
    return out, names, first_row


def _check_times(path: Path, t: np.ndarray, column: str, first_row: int = 2) -> None:
    rows = np.arange(t.size) + first_row
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise InputError(f"{path}: column {column!r} row {rows[bad[0]]} is {t[bad[0]]}; "
                         "remove or repair that sample")
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = bad[0] + 1
        kind = "duplicate" if d[bad[0]] == 0 else "goes backwards"
        raise InputError(f"{path}: {column!r} is not strictly increasing: row {rows[i]} ({t[i]:.9g}) {kind} "
                         f"after row {rows[i - 1]} ({t[i - 1]:.9g}); sort the log and drop duplicate samples")


def to_seconds(path: Path, t: np.ndarray, column: str, unit: str, spacing: tuple[float, float],
               what: str) -> np.ndarray:
    """Stamps in ``unit`` as seconds, refused when their spacing is implausible in seconds (another unit)."""
    if unit not in TIME_UNITS:
        raise InputError(f"unknown time unit {unit!r}; use one of {', '.join(TIME_UNITS)}")
    t_s = t * TIME_UNITS[unit]
    if t_s.size >= 2:
        dt = float(np.median(np.diff(t_s)))
        lo, hi = spacing
        if dt > 0 and not lo <= dt <= hi:
            fits = [u for u, k in TIME_UNITS.items() if lo <= dt / TIME_UNITS[unit] * k <= hi]
            guess = f"; it looks like {fits[-1] if dt > hi else fits[0]}: set {option('time_unit', fits[-1] if dt > hi else fits[0])}" \
                if fits else ""
            raise InputError(f"{path}: {what} column {column!r} advances {dt:.4g} s per sample read as {unit}, "
                             f"not plausible for a {what} ({lo:g} to {hi:g} s){guess}")
    return t_s


# ----------------------------------------------------------------------------------------------------------------
# joint logs


def read_joints(
    path: str | os.PathLike,
    joint_names: Sequence[str],
    frozen: Mapping[str, float] | None = None,
    angular: Iterable[str] | None = None,
    keep: Iterable[str] = (),
    time_unit: str = "s",
    mimic: Mapping[str, Mimic] | None = None,
) -> JointLog:
    """Read a joint log with the columns ``time`` and ``joint_names``.

    ``frozen`` joints may be missing (their value is used; a logged column that moves is an error);
    ``angular`` (default: all) are checked for values that look like degrees; ``keep`` names extra columns to
    keep as signals (e.g. contact flags); ``mimic`` joints (:class:`poecal.geometry.chain.Mimic`) take their
    value from their leader's column (a column of their own is not read).
    """
    path = Path(path)
    frozen = dict(frozen or {})
    keep = list(keep)
    logged = mimic_expansion(joint_names, _mimic_of(joint_names, frozen, mimic)).inputs
    wanted = ["time"] + list(dict.fromkeys(list(logged) + list(frozen) + keep))
    cols, names, first_row = read_columns(path, "joint log", wanted, required=["time"])
    return joints_from_columns(path, cols, names, joint_names, frozen, angular, keep, time_unit, first_row, mimic)


def _mimic_of(joint_names: Sequence[str], frozen: Mapping[str, float], mimic: Mapping[str, Mimic] | None) -> dict:
    return {j: m for j, m in (mimic or {}).items() if j in joint_names and j not in frozen}


def check_mimic_columns(path: Path, cols: Mapping[str, np.ndarray], joint_names: Sequence[str], q: np.ndarray,
                        mimic: Mapping[str, Mimic]) -> None:
    """A mimic joint's own column, where the log has one, must agree with what its leader's gives (within
    :data:`FROZEN_TOLERANCE`): a different multiplier or offset in the URDF would otherwise calibrate silently
    on the wrong joint values."""
    for j, m in mimic.items():
        if j not in cols:
            continue
        logged = np.asarray(cols[j], float)
        dev = np.abs(logged - q[:, list(joint_names).index(j)])
        dev = dev[np.isfinite(dev)]
        if dev.size and dev.max() > FROZEN_TOLERANCE:
            raise InputError(f"{path}: column {j!r} is up to {dev.max():.4g} off {m.multiplier:g} * {m.leader!r} + "
                             f"{m.offset:g}, its URDF <mimic>; fix the <mimic> multiplier or offset, or drop the "
                             "column (the leader's is used)")


def joints_from_columns(path: Path, cols: Mapping[str, np.ndarray], all_names: Sequence[str],
                        joint_names: Sequence[str], frozen: Mapping[str, float] | None = None,
                        angular: Iterable[str] | None = None, keep: Iterable[str] = (), time_unit: str = "s",
                        first_row: int = 2, mimic: Mapping[str, Mimic] | None = None) -> JointLog:
    """Validate joint columns read from ``path`` (``all_names``: every column the source has); mimic joints
    from their leaders' columns."""
    frozen = dict(frozen or {})
    mimic = _mimic_of(joint_names, frozen, mimic)
    if mimic:
        expansion = mimic_expansion(joint_names, mimic)
        inputs = expansion.inputs
        log = joints_from_columns(path, cols, all_names, inputs, frozen,
                                  None if angular is None else [j for j in angular if j in inputs], keep, time_unit,
                                  first_row)
        q = expansion.apply(log.q)
        check_mimic_columns(path, cols, joint_names, q, mimic)
        return replace(log, joint_names=tuple(joint_names), q=q,
                       ignored_columns=tuple(c for c in log.ignored_columns if c not in mimic))
    if "time" not in cols:
        raise InputError(f"{path}: no 'time' column; columns are {list(all_names)[:8]}; "
                         "rename the time column to 'time'")
    missing = [j for j in joint_names if j not in cols and j not in frozen]
    if missing:
        hints = []
        for m in missing[:3]:
            close = difflib.get_close_matches(m, [str(c) for c in all_names], n=2, cutoff=0.6)
            if close:
                hints.append(f"{m!r} ~ {close}")
        hint = f" (close: {'; '.join(hints)})" if hints else ""
        raise InputError(f"{path}: missing joint column(s) {missing[:8]}{hint}; add them or freeze each with "
                         f"{option('freeze', 'JOINT=VALUE')}")
    keep = list(keep)
    for k in keep:
        if k not in cols:
            raise InputError(f"{path}: signal column {k!r} not found; columns are {list(all_names)[:8]}")
    t = to_seconds(path, cols["time"], "time", time_unit, JOINT_SPACING_S, "joint log")
    _check_times(path, t, "time", first_row)
    if t.size < MIN_JOINT_SAMPLES:
        raise InputError(f"{path}: only {t.size} joint samples; need at least {MIN_JOINT_SAMPLES} to interpolate")
    present = [j for j in joint_names if j in cols]
    for c in present:
        bad = np.flatnonzero(~np.isfinite(cols[c]))
        if bad.size:
            raise InputError(f"{path}: column {c!r} row {bad[0] + first_row} is {cols[c][bad[0]]} (not a finite "
                             f"number); {bad.size} such row(s): repair them or cut the log")
    for j, value in frozen.items():
        if j in cols:
            dev = np.abs(cols[j] - value)
            dev = dev[np.isfinite(dev)]
            if dev.size and dev.max() > FROZEN_TOLERANCE:
                lo, hi = np.nanmin(cols[j]), np.nanmax(cols[j])
                raise InputError(f"{path}: joint {j!r} is frozen at {value:g} but the log has it at {lo:.4g} .. "
                                 f"{hi:.4g}; freeze it at its logged value, or do not freeze a joint that moves")
    q = np.column_stack([cols[j] if j in cols and j not in frozen else np.full(t.size, frozen[j])
                         for j in joint_names]) if joint_names else np.zeros((t.size, 0))
    for j in set(angular if angular is not None else joint_names) & set(present):
        peak = np.abs(q[:, list(joint_names).index(j)]).max()
        if peak > 2 * np.pi:
            raise InputError(f"{path}: column {j!r} reaches {peak:.4g}, more than 2 pi: it looks like degrees; "
                             "joint angles must be radians")
    ignored = tuple(str(c) for c in all_names if c not in set(joint_names) | {"time"} | set(keep) | set(frozen))
    signals = {k: cols[k] for k in keep}
    return JointLog(path, t, tuple(joint_names), q, ignored, signals)


# ----------------------------------------------------------------------------------------------------------------
# camera poses


def _read_tum_text(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8) values and the file line of each row; a fast vectorised read, a line-by-line one for errors."""
    try:
        with open(path, encoding="utf-8-sig") as f:
            text = f.read()
    except UnicodeDecodeError as e:
        raise InputError(f"{path}: not UTF-8 text at byte {e.start}; save the poses as UTF-8") from None
    fast = _read_tum_plain(path, text)
    if fast is not None:
        return fast
    lines = text.splitlines()
    try:  # numpy's C reader (twice as fast on an hour of poses); any doubt goes to the line-by-line read below
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # an empty file warns: it is read below, to be named there
            vals = np.loadtxt(io.StringIO(text.replace(",", " ")), comments="#", ndmin=2, dtype=float)
        if vals.shape[1] == 8:
            rows = np.array([k for k, ln in enumerate(lines, 1) if ln.split("#", 1)[0].replace(",", " ").strip()],
                            dtype=np.int64)
            if rows.size == len(vals):
                return vals, rows
    except (ValueError, UserWarning):
        pass
    body = [(k, ln.split("#", 1)[0].replace(",", " ").split()) for k, ln in enumerate(lines, 1)]
    body = [(k, parts) for k, parts in body if parts]
    for lineno, parts in body:
        if len(parts) != 8:
            raise InputError(f"{path}: line {lineno} has {len(parts)} fields, TUM format needs 8 "
                             "(timestamp tx ty tz qx qy qz qw)")
    try:
        vals = np.array([parts for _, parts in body], dtype=float).reshape(-1, 8)
    except ValueError:
        for lineno, parts in body:
            try:
                [float(x) for x in parts]
            except ValueError:
                raise InputError(f"{path}: line {lineno} has a non-numeric field: "
                                 f"{' '.join(parts)[:60]!r}") from None
        raise
    return vals, np.array([k for k, _ in body], dtype=np.int64)


def _read_tum_plain(path: Path, text: str) -> tuple[np.ndarray, np.ndarray] | None:
    """:func:`_read_tum_text` by pyarrow's CSV reader for the layout poses are written in (leading comment lines,
    then rows of eight numbers, one space apart: an hour of poses in a quarter of numpy's time, the same
    numbers); None for any other layout (comments or blank lines among the rows, commas, tabs, double spaces),
    which the general reader takes."""
    head = text.split("\n", 64)[:-1]  # (a longer header has comments in what follows: the general reader's)
    skip = _leading_comments(head, blank=True)
    body = text[sum(len(ln) + 1 for ln in head[:skip]):]
    if not body or any(c in body for c in ("#", ",", "\t", "  ", "\n\n", "\r\n\r\n")):
        return None
    import pyarrow as pa
    import pyarrow.csv as pcsv

    names = [f"c{i}" for i in range(8)]
    try:
        table = pcsv.read_csv(pa.py_buffer(body.encode()), read_options=pcsv.ReadOptions(column_names=names),
                              parse_options=pcsv.ParseOptions(delimiter=" "),
                              convert_options=pcsv.ConvertOptions(column_types={n: pa.float64() for n in names}))
    except (pa.ArrowInvalid, pa.ArrowTypeError, pa.ArrowNotImplementedError):
        return None
    if table.num_rows == 0 or any(table.column(n).null_count for n in names):
        return None
    vals = np.column_stack([files.numpy_column(table.column(n)) for n in names])  # (no pandas: 0.3 s to load)
    return vals, np.arange(1, len(vals) + 1, dtype=np.int64) + skip


def read_poses(path: str | os.PathLike, time_unit: str = "s") -> PoseLog:
    """Read camera poses: TUM text (``.tum``, ``.txt``), or CSV/Parquet with the TUM column names."""
    path = Path(path)
    _exists(path, "camera pose")
    if _suffix(path) in (".parquet", ".pq", ".csv"):
        cols, names, first_row = read_columns(path, "camera pose", TUM_COLUMNS, required=TUM_COLUMNS)
        missing = [c for c in TUM_COLUMNS if c not in cols]
        if missing:
            raise InputError(f"{path}: missing column(s) {missing}; camera poses need {' '.join(TUM_COLUMNS)}")
        vals = np.column_stack([cols[c] for c in TUM_COLUMNS])
        row_of = np.arange(len(vals)) + first_row
    else:
        vals, row_of = _read_tum_text(path)
    return poses_from_array(path, vals, row_of, time_unit)


def poses_from_array(path: Path, vals: np.ndarray, row_of: np.ndarray | None = None,
                     time_unit: str = "s") -> PoseLog:
    """Validate (N, 8) rows ``timestamp tx ty tz qx qy qz qw`` read from ``path``; see :func:`read_poses`."""
    vals = np.asarray(vals, float).reshape(-1, 8)
    row_of = np.arange(len(vals)) + 1 if row_of is None else np.asarray(row_of)
    if len(vals) < MIN_CAMERA_FRAMES:
        raise InputError(f"{path}: only {len(vals)} camera frame(s); need at least {MIN_CAMERA_FRAMES}")
    bad = np.argwhere(~np.isfinite(vals))
    if bad.size:
        r, c = bad[0]
        raise InputError(f"{path}: row {row_of[r]} field {TUM_COLUMNS[c]!r} is not a finite number; "
                         "repair or drop that frame")
    t = to_seconds(path, vals[:, 0], "timestamp", time_unit, CAMERA_SPACING_S, "camera pose log")
    _check_times(path, t, "timestamp", int(row_of[0]) if row_of.size else 1)
    quat = vals[:, 4:8]
    with np.errstate(over="ignore"):  # a component of 1e200 squares to inf: its norm is reported as such
        norms = np.linalg.norm(quat, axis=1)
    bad_q = np.flatnonzero(np.abs(norms - 1) > QUAT_NORM_TOLERANCE)
    if bad_q.size:
        i = bad_q[0]
        raise InputError(f"{path}: row {row_of[i]} quaternion norm is {norms[i]:.6g}, not 1; the file must hold "
                         "unit quaternions qx qy qz qw (in that order)")
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = lie.matrix_from_quat(quat[:, [3, 0, 1, 2]])  # file order x y z w; lie's w x y z
    T[:, :3, 3] = vals[:, 1:4]
    return PoseLog(path, t, T)


def write_tum(path: str | os.PathLike, time_s: np.ndarray, T_world_camera: np.ndarray, header: str = "") -> None:
    """Write poses in the TUM format (atomically), at full double precision."""
    T = np.asarray(T_world_camera, float).reshape(-1, 4, 4)
    q = np.asarray(lie.quat_from_matrix(T[:, :3, :3])).reshape(-1, 4)[:, [1, 2, 3, 0]]  # w x y z -> x y z w
    lines = [f"# {line}" for line in header.splitlines()] + ["# timestamp tx ty tz qx qy qz qw"]
    rows = np.column_stack([np.asarray(time_s, float), T[:, :3, 3], q])
    lines += [" ".join(repr(float(v)) for v in row) for row in rows]
    files.write_text(path, "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------------------------------------------
# tracker measurements (fixed-base calibration: a marker body on the tool, measured in the tracker's frame)

POSE_COLUMNS = ("x", "y", "z", "qx", "qy", "qz", "qw")


@dataclass(frozen=True, eq=False)
class Measurements:
    """Postures and what a tracker measured at each: marker points (N, M, 3) in the tracker's frame, or the
    marker body's pose (N, 4, 4); ``notes`` say what was dropped and why (a duplicated point)."""

    path: Path
    joint_names: tuple[str, ...]
    q: np.ndarray  # (N, n)
    points: np.ndarray | None = None  # (N, M, 3)
    poses: np.ndarray | None = None  # (N, 4, 4)
    point_ids: tuple[int, ...] = ()  # the file's numbers of the points kept (x1 y1 z1 -> 1)
    rows: np.ndarray | None = None  # file line of each posture
    notes: tuple[str, ...] = ()

    @property
    def count(self) -> int:
        return int(self.q.shape[0])

    def select(self, rows) -> "Measurements":
        return Measurements(self.path, self.joint_names, self.q[rows],
                            None if self.points is None else self.points[rows],
                            None if self.poses is None else self.poses[rows], self.point_ids,
                            None if self.rows is None else self.rows[rows], self.notes)

    @property
    def equations(self) -> int:
        return self.count * (3 * self.points.shape[1] if self.points is not None else 6)


def read_measurements(path: str | os.PathLike, joint_names: Sequence[str],
                      frozen: Mapping[str, float] | None = None, mimic: Mapping[str, Mimic] | None = None,
                      missing_fix: str | None = None) -> Measurements:
    """A tracker calibration file: one row per posture, a column per chain joint (URDF names) and either
    marker points ``x1,y1,z1, x2,y2,z2, ...`` (metres, tracker frame; FIGAROH's layout) or a tracked body's
    pose ``x,y,z,qx,qy,qz,qw``; ``mimic`` joints take their value from their leader's column. ``missing_fix``:
    what the error of a missing joint column tells to do (default: add it or hold it with ``--freeze``)."""
    frozen = dict(frozen or {})
    mimic = _mimic_of(joint_names, frozen, mimic)
    if mimic:
        expansion = mimic_expansion(joint_names, mimic)
        meas = read_measurements(path, expansion.inputs, frozen, missing_fix=missing_fix)
        q = expansion.apply(meas.q)
        cols, _, _ = read_columns(Path(path), "measurement", list(mimic), required=[])
        check_mimic_columns(Path(path), cols, joint_names, q, mimic)  # one row per posture, as read
        return replace(meas, joint_names=tuple(joint_names), q=q)
    import re

    path = Path(path)
    _exists(path, "measurement")
    probe, names, first_row = read_columns(path, "measurement", [], required=[])
    point_cols: dict[int, dict[str, str]] = {}
    for c in names:
        m = re.fullmatch(r"([xyz])(\d+)", c)
        if m:
            point_cols.setdefault(int(m.group(2)), {})[m.group(1)] = c
    has_pose = [c for c in POSE_COLUMNS if c in names]
    if point_cols and has_pose:
        raise InputError(f"{path}: has marker points (x1 y1 z1 ...) and a pose (x y z qx qy qz qw); keep one")
    if not point_cols and not has_pose:
        raise InputError(f"{path}: no measurement columns; give marker points x1,y1,z1 (x2,y2,z2, ...) or a pose "
                         "x,y,z,qx,qy,qz,qw, in metres in the tracker's frame")
    for k, cols in sorted(point_cols.items()):
        missing = [f"{a}{k}" for a in "xyz" if a not in cols]
        if missing:
            raise InputError(f"{path}: marker {k} has {', '.join(sorted(cols.values()))} but no {', '.join(missing)}; "
                             "each point needs its x, y and z")
    if has_pose and len(has_pose) != len(POSE_COLUMNS):
        raise InputError(f"{path}: the pose needs {' '.join(POSE_COLUMNS)}; missing "
                         f"{[c for c in POSE_COLUMNS if c not in has_pose]}")
    measured = [point_cols[k][a] for k in sorted(point_cols) for a in "xyz"] if point_cols else list(POSE_COLUMNS)
    wanted = list(dict.fromkeys(list(joint_names) + measured))
    cols, names, first_row = read_columns(path, "measurement", wanted, required=measured)
    missing = [j for j in joint_names if j not in cols and j not in frozen]
    if missing:
        close = difflib.get_close_matches(missing[0], names, n=2, cutoff=0.6)
        raise InputError(f"{path}: missing joint column(s) {missing[:6]}{f' (close: {close})' if close else ''}; "
                         + (missing_fix or f"add them or hold them with {option('freeze', 'JOINT=VALUE')}"))
    n = len(cols[measured[0]]) if measured[0] in cols else 0
    if n == 0:
        raise InputError(f"{path}: no postures; one row per posture")
    rows = np.arange(n) + first_row
    for c in [j for j in joint_names if j in cols] + measured:
        bad = np.flatnonzero(~np.isfinite(cols[c]))
        if bad.size:
            raise InputError(f"{path}: column {c!r} row {rows[bad[0]]} is {cols[c][bad[0]]} (not a finite number); "
                             "repair or drop that posture")
    q = np.column_stack([cols[j] if j in cols else np.full(n, frozen[j]) for j in joint_names]) if joint_names \
        else np.zeros((n, 0))
    notes = []
    if point_cols:
        ids = sorted(point_cols)
        P = np.stack([np.column_stack([cols[point_cols[k][a]] for a in "xyz"]) for k in ids], axis=1)  # (N, M, 3)
        keep = []
        for i, k in enumerate(ids):
            dup = next((ids[j] for j in keep if np.max(np.abs(P[:, i] - P[:, j])) < 1e-9), None)
            if dup is not None:
                notes.append(f"point {k} repeats point {dup} in every row; it is left out")
            else:
                keep.append(i)
        P = P[:, keep]
        ids = [ids[i] for i in keep]
        if P.shape[1] >= 2:
            spread = np.linalg.svd(P - P.mean(1, keepdims=True), compute_uv=False)  # (N, 3)
            if P.shape[1] == 2 or np.all(spread[:, 1] < 1e-3 * np.maximum(spread[:, 0], 1e-12)):
                notes.append(f"points {', '.join(map(str, ids))} are collinear: the marker body's rotation about "
                             "their line is not measured (its pose is not determined, its points are)")
        return Measurements(path, tuple(joint_names), q, points=P, point_ids=tuple(ids), rows=rows, notes=tuple(notes))
    vals = np.column_stack([cols[c] for c in POSE_COLUMNS])
    pl = poses_from_array(path, np.c_[np.arange(n, dtype=float), vals], rows)
    return Measurements(path, tuple(joint_names), q, poses=pl.T_world_camera, rows=rows)


def write_measurements(path: str | os.PathLike, joint_names: Sequence[str], q: np.ndarray,
                       points: np.ndarray | None = None, poses: np.ndarray | None = None) -> Path:
    """Write postures in the layout :func:`read_measurements` reads (CSV or Parquet by suffix): marker points
    ``x1,y1,z1, ...`` (N, M, 3) or poses (N, 4, 4) as ``x,y,z,qx,qy,qz,qw``, then one column per joint."""
    from ..geometry import lie

    path = Path(path)
    q = np.asarray(q, float).reshape(len(q), -1)
    cols: dict[str, np.ndarray] = {}
    if points is not None:
        P = np.asarray(points, float)
        for k in range(P.shape[1]):
            for a, axis in enumerate("xyz"):
                cols[f"{axis}{k + 1}"] = P[:, k, a]
    else:
        T = np.asarray(poses, float)
        quat = np.asarray(lie.quat_from_matrix(T[:, :3, :3])).reshape(-1, 4)  # w x y z
        for a, c in enumerate("xyz"):
            cols[c] = T[:, a, 3]
        for a, c in enumerate(("qw", "qx", "qy", "qz")):
            cols[c] = quat[:, a]
        cols = {c: cols[c] for c in POSE_COLUMNS}
    for k, j in enumerate(joint_names):
        cols[j] = q[:, k]
    if _suffix(path) in (".parquet", ".pq"):
        files.write_table(path, cols)
    else:
        lines = [",".join(cols)] + [",".join(repr(float(v)) for v in row) for row in zip(*cols.values())]
        files.write_text(path, "\n".join(lines) + "\n")
    return path
