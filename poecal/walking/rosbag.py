"""ROS 2 bags in and out (optional extra: ``pip install 'poecal[ros]'``, the ``rosbags`` package).

A bag (a folder with ``metadata.yaml``, or a single ``.mcap`` / ``.db3`` file; sqlite3 or MCAP storage) gives
the joint log and the camera poses of a walk:

- joints from ``sensor_msgs/msg/JointState`` (positions by name); messages that lack a chain joint are skipped
  and counted, a joint no message ever names is an error;
- poses from ``geometry_msgs/msg/PoseStamped``, ``nav_msgs/msg/Odometry``, or ``tf2_msgs/msg/TFMessage``
  (``/tf``) with ``pose_frames = (PARENT, CHILD)``: the transforms from PARENT to CHILD.

Times are the header stamps (the bag's receive time where a stamp is zero): ROS time, seconds since 1970, one
clock for both streams. Messages with a stamp equal to the previous one of their topic are skipped and
counted. :func:`write` writes a walk as a bag (the simulator's ``--format bag``).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from .. import files
from ..errors import InputError, option
from ..geometry import lie
from ..geometry.chain import Mimic, mimic_expansion
from .data import JointLog, PoseLog, joints_from_columns, poses_from_array

__all__ = ["JOINT_STATE", "POSE_TYPES", "STORAGES", "BagSource", "BagWalk", "read", "write"]

JOINT_STATE = "sensor_msgs/msg/JointState"
POSE_TYPES = {"PoseStamped": "geometry_msgs/msg/PoseStamped", "Odometry": "nav_msgs/msg/Odometry",
              "TFMessage": "tf2_msgs/msg/TFMessage"}
STORAGES = ("mcap", "sqlite3")


@dataclass(frozen=True)
class BagSource:
    """Where a walk is in a bag."""

    path: Path
    joint_topic: str = "/joint_states"
    pose_topic: str = "/vo/pose"
    pose_frames: tuple[str, str] | None = None  # TFMessage: (parent, child)

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))
        if self.pose_frames is not None:
            object.__setattr__(self, "pose_frames", tuple(self.pose_frames))


@dataclass(frozen=True, eq=False)
class BagWalk:
    joints: JointLog
    poses: PoseLog
    report: dict = field(default_factory=dict)  # topics, types, message counts, what was skipped and why


def _rosbags():
    try:
        from rosbags.highlevel import AnyReader
    except ImportError:
        raise InputError("reading ROS 2 bags needs the rosbags package; pip install 'poecal[ros]'") from None
    return AnyReader


def _stamp(msg, bag_ns: int) -> float:
    h = getattr(msg, "header", None)
    if h is not None and (h.stamp.sec or h.stamp.nanosec):
        return h.stamp.sec + 1e-9 * h.stamp.nanosec
    return bag_ns * 1e-9


def _short(msgtype: str) -> str:
    return msgtype.rsplit("/", 1)[-1]


def read(source: BagSource, joint_names: Sequence[str], frozen: Mapping[str, float] | None = None,
         angular=None, mimic: Mapping[str, Mimic] | None = None) -> BagWalk:
    """The joint log (columns ``joint_names``; ``mimic`` joints from their leaders) and camera poses of a bag;
    see the module docstring."""
    AnyReader = _rosbags()
    path = source.path
    files.check_regular(path, "bag")
    if not path.exists():
        raise InputError(f"{path}: bag not found; give the bag folder (with metadata.yaml) or its .mcap/.db3 file")
    if path.is_dir() and path.suffix == ".bag":
        raise InputError(f"{path}: a ROS 2 bag folder whose name ends in .bag reads as a ROS 1 bag; rename the "
                         "folder (or give its .mcap/.db3 file)")
    frozen = dict(frozen or {})
    chain_joints = tuple(joint_names)
    joint_names = mimic_expansion(chain_joints, {j: m for j, m in (mimic or {}).items() if j not in frozen}).inputs
    needed = [j for j in joint_names if j not in frozen]
    joint_rows, pose_rows = [], []
    seen_names: set[str] = set()
    skipped_missing = 0
    tf_other, tf_pairs = 0, set()
    try:
        with AnyReader([path]) as reader:
            topics = {c.topic: c.msgtype for c in reader.connections}
            listing = ", ".join(f"{t} ({_short(m)})" for t, m in sorted(topics.items()))
            for role, t in (("joint", source.joint_topic), ("pose", source.pose_topic)):
                if t not in topics:
                    raise InputError(f"{path}: no topic {t!r} for the {role}s; the bag has {listing}")
            jt, pt = topics[source.joint_topic], topics[source.pose_topic]
            if jt != JOINT_STATE:
                raise InputError(f"{path}: topic {source.joint_topic!r} is {jt}, expected {JOINT_STATE}")
            if pt not in POSE_TYPES.values():
                raise InputError(f"{path}: topic {source.pose_topic!r} is {pt}, expected one of "
                                 f"{', '.join(POSE_TYPES.values())}")
            is_tf = pt == POSE_TYPES["TFMessage"]
            if is_tf and source.pose_frames is None:
                raise InputError(f"{path}: topic {source.pose_topic!r} carries transforms; name the camera's "
                                 f"with {option('pose_frames', 'PARENT CHILD')}")
            conns = [c for c in reader.connections if c.topic in (source.joint_topic, source.pose_topic)]
            for conn, bag_ns, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                if conn.topic == source.joint_topic:
                    names = list(msg.name)
                    if len(set(names)) != len(names):
                        twice = sorted({j for j in names if names.count(j) > 1})
                        raise InputError(f"{path}: message {len(joint_rows) + skipped_missing + 1} on "
                                         f"{source.joint_topic!r} names joint(s) {twice[:4]} twice; which value "
                                         "is the joint's is not known: fix the publisher")
                    seen_names.update(names)
                    pos = dict(zip(names, np.asarray(msg.position, float)))
                    if any(j not in pos for j in needed):
                        skipped_missing += 1
                        continue
                    joint_rows.append([_stamp(msg, bag_ns)] + [pos.get(j, frozen.get(j, np.nan)) for j in joint_names])
                elif is_tf:
                    for tr in msg.transforms:
                        pair = (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))
                        if pair != tuple(f.lstrip("/") for f in source.pose_frames):
                            tf_other += 1
                            tf_pairs.add(pair)
                            continue
                        p, o = tr.transform.translation, tr.transform.rotation
                        pose_rows.append([_stamp(tr, bag_ns), p.x, p.y, p.z, o.x, o.y, o.z, o.w])
                else:
                    pose = msg.pose.pose if pt == POSE_TYPES["Odometry"] else msg.pose
                    p, o = pose.position, pose.orientation
                    pose_rows.append([_stamp(msg, bag_ns), p.x, p.y, p.z, o.x, o.y, o.z, o.w])
    except InputError:
        raise
    except Exception as e:  # rosbags raises its own error types for unreadable bags
        first = str(e).splitlines()[0] if str(e) else ""
        raise InputError(f"{path}: cannot read the bag ({type(e).__name__}: {first[:160]}); check that it is a "
                         "ROS 2 bag (sqlite3 or MCAP)") from None
    never = [j for j in needed if j not in seen_names]
    if never:
        raise InputError(f"{path}: joint(s) {never[:6]} never appear on {source.joint_topic!r}; check the names "
                         f"or hold them with {option('freeze', 'JOINT=VALUE')}")
    if not joint_rows:
        raise InputError(f"{path}: no message on {source.joint_topic!r} has all of the chain's joints "
                         f"({skipped_missing} skipped); the robot may publish them on several topics")
    if not pose_rows:
        what = f"no transform {source.pose_frames[0]} -> {source.pose_frames[1]}" if source.pose_frames and \
            topics[source.pose_topic] == POSE_TYPES["TFMessage"] else "no message"
        if tf_pairs:  # the transforms the bag does have, for the right --pose-frames
            what += f" (the bag has {option('pose_frames')} {', '.join(f'{a} {b}' for a, b in sorted(tf_pairs)[:8])})"
        raise InputError(f"{path}: {what} on {source.pose_topic!r}; check the topic and frames")
    J, dup_j = _increasing(path, source.joint_topic, np.asarray(joint_rows, float))
    P, dup_p = _increasing(path, source.pose_topic, np.asarray(pose_rows, float))
    cols = {"time": J[:, 0], **{j: J[:, k + 1] for k, j in enumerate(joint_names)}}
    joints = joints_from_columns(path, cols, ["time", *joint_names], chain_joints, frozen, angular, mimic=mimic)
    poses = poses_from_array(path, P)
    report = {
        "bag": str(path),
        "joint_topic": {"name": source.joint_topic, "type": jt, "messages": len(joint_rows) + skipped_missing,
                        "used": int(J.shape[0]), "skipped_missing_joints": skipped_missing,
                        "skipped_duplicate_stamps": dup_j},
        "pose_topic": {"name": source.pose_topic, "type": pt, "messages": len(pose_rows) + (tf_other if is_tf else 0),
                       "used": int(P.shape[0]), "skipped_duplicate_stamps": dup_p,
                       **({"frames": list(source.pose_frames), "skipped_other_frames": tf_other} if is_tf else {})},
    }
    return BagWalk(joints, poses, report)


def _increasing(path: Path, topic: str, rows: np.ndarray) -> tuple[np.ndarray, int]:
    """Rows in the bag's order, a repeated stamp's later rows dropped (and how many were); a stamp that goes
    backwards is an error, as in a CSV log: a clock that jumped back, not an order to repair silently."""
    d = np.diff(rows[:, 0])
    back = np.flatnonzero(d < 0)
    if back.size:
        i = int(back[0]) + 1
        raise InputError(f"{path}: the stamps on {topic!r} go backwards at message {i + 1} ({rows[i, 0]:.9f} s "
                         f"after {rows[i - 1, 0]:.9f} s); a clock jumped back: cut the bag there or fix the stamps")
    keep = np.r_[True, d > 0]
    return rows[keep], int((~keep).sum())


# ----------------------------------------------------------------------------------------------------------------
# writing


def write(path: str | os.PathLike, joints: JointLog, poses: PoseLog, joint_topic: str = "/joint_states",
          pose_topic: str = "/vo/pose", pose_type: str = "PoseStamped", storage: str = "mcap",
          frames: tuple[str, str] = ("odom", "camera"), stamp_offset_s: float = 0.0) -> Path:
    """Write a walk as a ROS 2 bag (a folder) with rosbags' writer: joints as JointState, poses as
    PoseStamped, Odometry or TFMessage (``frames`` parent -> child), stamps shifted by ``stamp_offset_s``."""
    try:
        from rosbags.rosbag2 import StoragePlugin, Writer
        from rosbags.typesys import Stores, get_typestore
    except ImportError:
        raise InputError("writing ROS 2 bags needs the rosbags package; pip install 'poecal[ros]'") from None
    if pose_type not in POSE_TYPES:
        raise InputError(f"unknown pose message {pose_type!r}; use one of {', '.join(POSE_TYPES)}")
    if storage not in STORAGES:
        raise InputError(f"unknown bag storage {storage!r}; use one of {', '.join(STORAGES)}")
    path = Path(path)
    ts = get_typestore(Stores.ROS2_HUMBLE)
    T = ts.types

    def stamp(t):
        ns = int(round((t + stamp_offset_s) * 1e9))
        return ns, T["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)

    def header(t, frame=""):
        ns, st = stamp(t)
        return ns, T["std_msgs/msg/Header"](stamp=st, frame_id=frame)

    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    q_xyzw = np.asarray(lie.quat_from_matrix(poses.T_world_camera[:, :3, :3])).reshape(-1, 4)[:, [1, 2, 3, 0]]
    msgtype = POSE_TYPES[pose_type]
    events = [(t, 0, k) for k, t in enumerate(joints.time_s)] + [(t, 1, k) for k, t in enumerate(poses.time_s)]
    events.sort()
    with Writer(path, version=9, storage_plugin=plugin) as w:
        cj = w.add_connection(joint_topic, JOINT_STATE, typestore=ts)
        cp = w.add_connection(pose_topic, msgtype, typestore=ts)
        empty = np.zeros(0)
        for t, kind, k in events:
            if kind == 0:
                ns, h = header(t)
                msg = T[JOINT_STATE](header=h, name=list(joints.joint_names), position=np.asarray(joints.q[k], float),
                                     velocity=empty, effort=empty)
                w.write(cj, ns, ts.serialize_cdr(msg, JOINT_STATE))
                continue
            p, q = poses.T_world_camera[k, :3, 3], q_xyzw[k]
            ns, h = header(t, frames[0])
            point = T["geometry_msgs/msg/Point"](x=float(p[0]), y=float(p[1]), z=float(p[2]))
            quat = T["geometry_msgs/msg/Quaternion"](x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))
            pose = T["geometry_msgs/msg/Pose"](position=point, orientation=quat)
            if pose_type == "PoseStamped":
                msg = T[msgtype](header=h, pose=pose)
            elif pose_type == "Odometry":
                zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
                msg = T[msgtype](header=h, child_frame_id=frames[1],
                                 pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36)),
                                 twist=T["geometry_msgs/msg/TwistWithCovariance"](
                                     twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                     covariance=np.zeros(36)))
            else:
                tr = T["geometry_msgs/msg/Transform"](
                    translation=T["geometry_msgs/msg/Vector3"](x=float(p[0]), y=float(p[1]), z=float(p[2])),
                    rotation=quat)
                msg = T[msgtype](transforms=[T["geometry_msgs/msg/TransformStamped"](
                    header=h, child_frame_id=frames[1], transform=tr)])
            w.write(cp, ns, ts.serialize_cdr(msg, msgtype))
    return path
