"""Reading and validating walking logs: joint encoders and camera (visual/lidar odometry) poses.

Joint log: CSV or Parquet with a ``time`` column in seconds and one column per joint named as in the URDF
(radians; prismatic joints in metres). Camera poses: the TUM trajectory format
(``timestamp tx ty tz qx qy qz qw``, space separated, ``#`` comments; the pose of the camera link in the
odometry's world frame), or CSV/Parquet with those column names. Every problem is reported as one line naming
the file, the row or column, and the fix.
"""

from __future__ import annotations

import difflib
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterable, Mapping, Sequence

import numpy as np
import pandas as pd
from scipy.spatial.transform import Rotation

from .errors import InputError

TUM_COLUMNS = ("timestamp", "tx", "ty", "tz", "qx", "qy", "qz", "qw")
MIN_JOINT_SAMPLES = 4  # a cubic spline needs four
MIN_CAMERA_FRAMES = 2
QUAT_NORM_TOLERANCE = 1e-3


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


# ----------------------------------------------------------------------------------------------------------------


def _read_table(path: Path, what: str) -> pd.DataFrame:
    if not path.exists():
        raise InputError(f"{path}: {what} file not found; check the path")
    suffix = path.suffix.lower()
    try:
        if suffix in (".parquet", ".pq"):
            return pd.read_parquet(path)
        if suffix in (".csv", ".txt", ""):
            return pd.read_csv(path, comment="#", skipinitialspace=True)
    except (ValueError, OSError, pd.errors.ParserError) as e:
        first = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise InputError(f"{path}: cannot parse {what} ({first}); check the file format") from None
    raise InputError(f"{path}: unknown {what} format {suffix!r}; use .csv or .parquet")


def _check_times(path: Path, t: np.ndarray, column: str, rows: np.ndarray | None = None) -> None:
    """``rows``: file row of each sample (default: CSV rows, the header being row 1)."""
    rows = np.arange(t.size) + 2 if rows is None else rows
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


def _check_finite(path: Path, df: pd.DataFrame, columns: Iterable[str], row_offset: int = 2) -> None:
    for c in columns:
        vals = pd.to_numeric(df[c], errors="coerce").to_numpy(float)
        bad = np.flatnonzero(~np.isfinite(vals))
        if bad.size:
            raw = df[c].iloc[bad[0]]
            raw = raw.item() if hasattr(raw, "item") else raw
            raise InputError(f"{path}: column {c!r} row {bad[0] + row_offset} is {raw} (not a finite number); "
                             f"{bad.size} such row(s): repair them or cut the log")


def read_joints(
    path: str | os.PathLike,
    joint_names: Sequence[str],
    frozen: Mapping[str, float] | None = None,
    angular: Iterable[str] | None = None,
    keep: Iterable[str] = (),
) -> JointLog:
    """Read a joint log with the columns ``time`` and ``joint_names``.

    ``frozen`` joints may be missing (their value is used); ``angular`` (default: all) are checked for values
    that look like degrees; ``keep`` names extra columns to keep as signals (e.g. contact flags).
    """
    path = Path(path)
    return joints_from_frame(path, _read_table(path, "joint log"), joint_names, frozen, angular, keep)


def joints_from_frame(
    path: Path,
    df: pd.DataFrame,
    joint_names: Sequence[str],
    frozen: Mapping[str, float] | None = None,
    angular: Iterable[str] | None = None,
    keep: Iterable[str] = (),
) -> JointLog:
    """Validate a joint table (``time`` + joint columns) read from ``path``; see :func:`read_joints`."""
    frozen = dict(frozen or {})
    if "time" not in df.columns:
        raise InputError(f"{path}: no 'time' column (seconds); columns are {list(df.columns)[:8]}; "
                         "rename the time column to 'time'")
    missing = [j for j in joint_names if j not in df.columns and j not in frozen]
    if missing:
        hints = []
        for m in missing[:3]:
            close = difflib.get_close_matches(m, [str(c) for c in df.columns], n=2, cutoff=0.6)
            if close:
                hints.append(f"{m!r} ~ {close}")
        hint = f" (close: {'; '.join(hints)})" if hints else ""
        raise InputError(f"{path}: missing joint column(s) {missing}{hint}; add them or freeze each with "
                         "--freeze JOINT=VALUE")
    keep = list(keep)
    for k in keep:
        if k not in df.columns:
            raise InputError(f"{path}: signal column {k!r} not found; columns are {list(df.columns)[:8]}")
    present = [j for j in joint_names if j in df.columns]
    _check_finite(path, df, ["time"] + present)
    t = pd.to_numeric(df["time"]).to_numpy(float)
    _check_times(path, t, "time")
    if t.size < MIN_JOINT_SAMPLES:
        raise InputError(f"{path}: only {t.size} joint samples; need at least {MIN_JOINT_SAMPLES} to interpolate")
    q = np.column_stack([pd.to_numeric(df[j]).to_numpy(float) if j in df.columns else np.full(t.size, frozen[j])
                         for j in joint_names]) if joint_names else np.zeros((t.size, 0))
    for j in set(angular if angular is not None else joint_names) & set(present):
        peak = np.abs(q[:, list(joint_names).index(j)]).max()
        if peak > 2 * np.pi:
            raise InputError(f"{path}: column {j!r} reaches {peak:.4g}, more than 2 pi: it looks like degrees; "
                             "joint angles must be radians")
    ignored = tuple(str(c) for c in df.columns if c not in set(joint_names) | {"time"} | set(keep))
    signals = {k: df[k].to_numpy() for k in keep}
    return JointLog(path, t, tuple(joint_names), q, ignored, signals)


def read_poses(path: str | os.PathLike) -> PoseLog:
    """Read camera poses: TUM text (``.tum``, ``.txt``), or CSV/Parquet with the TUM column names."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix in (".parquet", ".pq", ".csv"):
        df = _read_table(path, "camera pose")
        missing = [c for c in TUM_COLUMNS if c not in df.columns]
        if missing:
            raise InputError(f"{path}: missing column(s) {missing}; camera poses need {' '.join(TUM_COLUMNS)}")
        row_of = np.arange(len(df)) + 2
    else:
        if not path.exists():
            raise InputError(f"{path}: camera pose file not found; check the path")
        rows, row_of = [], []
        with open(path, encoding="utf-8", errors="replace") as f:
            for lineno, line in enumerate(f, 1):
                s = line.split("#", 1)[0].strip()
                if not s:
                    continue
                parts = s.replace(",", " ").split()
                if len(parts) != 8:
                    raise InputError(f"{path}: line {lineno} has {len(parts)} fields, TUM format needs 8 "
                                     "(timestamp tx ty tz qx qy qz qw)")
                try:
                    rows.append([float(x) for x in parts])
                except ValueError:
                    raise InputError(f"{path}: line {lineno} has a non-numeric field: {s[:60]!r}") from None
                row_of.append(lineno)
        df = pd.DataFrame(rows, columns=list(TUM_COLUMNS))
        row_of = np.asarray(row_of)
    return poses_from_array(path, df[list(TUM_COLUMNS)].apply(pd.to_numeric, errors="coerce").to_numpy(float),
                            row_of)


def poses_from_array(path: Path, vals: np.ndarray, row_of: np.ndarray | None = None) -> PoseLog:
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
    t = vals[:, 0]
    _check_times(path, t, "timestamp", row_of)
    quat = vals[:, 4:8]
    norms = np.linalg.norm(quat, axis=1)
    bad_q = np.flatnonzero(np.abs(norms - 1) > QUAT_NORM_TOLERANCE)
    if bad_q.size:
        i = bad_q[0]
        raise InputError(f"{path}: row {row_of[i]} quaternion norm is {norms[i]:.6g}, not 1; the file must hold "
                         "unit quaternions qx qy qz qw (in that order)")
    T = np.tile(np.eye(4), (len(t), 1, 1))
    T[:, :3, :3] = Rotation.from_quat(quat / norms[:, None]).as_matrix()  # scipy: (x, y, z, w)
    T[:, :3, 3] = vals[:, 1:4]
    return PoseLog(path, t, T)


def write_tum(path: str | os.PathLike, time_s: np.ndarray, T_world_camera: np.ndarray, header: str = "") -> None:
    """Write poses in the TUM format (atomically), at full double precision."""
    from . import files

    quat = Rotation.from_matrix(np.asarray(T_world_camera)[:, :3, :3]).as_quat()
    lines = [f"# {line}" for line in header.splitlines()] + ["# timestamp tx ty tz qx qy qz qw"]
    for t, T, q in zip(time_s, T_world_camera, quat):
        lines.append(" ".join([repr(float(t))] + [repr(float(v)) for v in T[:3, 3]] + [repr(float(v)) for v in q]))
    files.write_text(path, "\n".join(lines) + "\n")


# ----------------------------------------------------------------------------------------------------------------
# ROS 2 bags (optional extra: pip install 'poecal[ros]')


def _stamp(msg, bag_ns: int) -> float:
    h = getattr(msg, "header", None)
    if h is not None and (h.stamp.sec or h.stamp.nanosec):
        return h.stamp.sec + 1e-9 * h.stamp.nanosec
    return bag_ns * 1e-9


def read_rosbag(
    path: str | os.PathLike,
    joint_topic: str,
    pose_topic: str,
    joint_names: Sequence[str],
    frozen: Mapping[str, float] | None = None,
) -> tuple[JointLog, PoseLog]:
    """Joint log and camera poses from a ROS 2 bag (sqlite3 or MCAP directory) read with ``rosbags``.

    ``joint_topic`` carries ``sensor_msgs/JointState`` (positions by joint name); ``pose_topic`` carries
    ``geometry_msgs/PoseStamped`` or ``nav_msgs/Odometry``. Times are the message header stamps (the bag's
    receive time where a header stamp is zero). JointState messages that lack a chain joint are skipped.
    """
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise InputError(f"{path}: reading ROS 2 bags needs the rosbags package; pip install 'poecal[ros]'") from None
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: bag not found; give the bag directory (with metadata.yaml)")
    frozen = dict(frozen or {})
    needed = [j for j in joint_names if j not in frozen]
    rows, poses, skipped = [], [], 0
    try:
        with AnyReader([path]) as reader:
            topics = {c.topic: c for c in reader.connections}
            for t in (joint_topic, pose_topic):
                if t not in topics:
                    raise InputError(f"{path}: no topic {t!r}; topics are {sorted(topics)}")
            jt, pt = topics[joint_topic].msgtype, topics[pose_topic].msgtype
            if not jt.endswith("JointState"):
                raise InputError(f"{path}: topic {joint_topic!r} is {jt}, expected sensor_msgs/msg/JointState")
            if not (pt.endswith("PoseStamped") or pt.endswith("Odometry")):
                raise InputError(f"{path}: topic {pose_topic!r} is {pt}, expected geometry_msgs/msg/PoseStamped "
                                 "or nav_msgs/msg/Odometry")
            conns = [c for c in reader.connections if c.topic in (joint_topic, pose_topic)]
            for conn, bag_ns, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic == joint_topic:
                    pos = dict(zip(msg.name, np.asarray(msg.position, float)))
                    if any(j not in pos for j in needed):
                        skipped += 1
                        continue
                    rows.append([_stamp(msg, bag_ns)] + [pos.get(j, frozen.get(j, np.nan)) for j in joint_names])
                else:
                    pose = msg.pose.pose if pt.endswith("Odometry") else msg.pose
                    p, o = pose.position, pose.orientation
                    poses.append([_stamp(msg, bag_ns), p.x, p.y, p.z, o.x, o.y, o.z, o.w])
    except InputError:
        raise
    except Exception as e:  # rosbags raises its own error types for unreadable bags
        raise InputError(f"{path}: cannot read the bag ({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})"
                         ) from None
    if not rows:
        raise InputError(f"{path}: no JointState message on {joint_topic!r} has all of {needed[:6]}... "
                         f"({skipped} skipped); check the joint names or freeze the missing joints")
    df = pd.DataFrame(rows, columns=["time"] + list(joint_names)).sort_values("time", kind="stable")
    joints = joints_from_frame(path, df.reset_index(drop=True), joint_names, frozen)
    vals = np.asarray(poses, float)
    if vals.size:
        vals = vals[np.argsort(vals[:, 0], kind="stable")]
    return joints, poses_from_array(path, vals.reshape(-1, 8))
