"""Measurement pairs ``(q_a, q_b, dg_ab)`` from a walking log, per support phase.

Strategies:
- ``consecutive`` (the paper's): frames k, k+1 of one phase. Right for frame-to-frame odometry whose error
  accumulates per increment; but 1/30 s apart the joints move ~0.01 rad, so each pair carries little signal.
- ``span``: every pair of frames of one phase at most ``max_span_s`` apart. Right for keyframe odometry or
  lidar odometry whose pose error does not accumulate within a step: long baselines amplify noise far less.
- ``anchored``: every frame of one phase against the phase's first frame, ``(first, k)`` for all k including
  the first itself (``dg = I``). The solver fits these against one unknown pose of the support sole per phase
  (:class:`poecal.solve.Observations` ``groups``), which is the exact model of per-pose (keyframe, map-based,
  motion-capture) noise: each frame carries its own independent error, no pair shares one with another.

The table has one row per pair: ``foot``, ``phase``, ``frame_a``, ``frame_b``, ``t_a_s``, ``t_b_s``, the joint
angles ``q_a.<joint>`` / ``q_b.<joint>`` (rad, prismatic m) and the measured increment
``dg = T_a^-1 T_b`` as ``dg_r00 .. dg_r22`` and ``dg_x_m, dg_y_m, dg_z_m``. It round-trips through Parquet.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
import pandas as pd

from . import support as support_mod
from . import sync as sync_mod
from .chain import Chain
from .data import JointLog, PoseLog
from .errors import InputError

STRATEGIES = ("consecutive", "span", "anchored")
DG_COLUMNS = tuple(f"dg_r{i}{j}" for i in range(3) for j in range(3)) + ("dg_x_m", "dg_y_m", "dg_z_m")


def frame_pairs(phase: np.ndarray, frame: np.ndarray, time_s: np.ndarray, strategy: str = "consecutive",
                max_span_s: float = 0.5) -> np.ndarray:
    """(P, 2) row indices (into the frame arrays) of the pairs, within phases (phase >= 0).

    >>> frame_pairs(np.array([0, 0, 0, -1, 1, 1]), np.arange(6), np.arange(6) * 0.1)
    array([[0, 1],
           [1, 2],
           [4, 5]])
    >>> frame_pairs(np.array([0, 0, 0, -1, 1, 1]), np.arange(6), np.arange(6) * 0.1, "anchored")[:, 1]
    array([0, 1, 2, 4, 5])
    """
    if strategy not in STRATEGIES:
        raise InputError(f"unknown pair strategy {strategy!r}; use one of {', '.join(STRATEGIES)}")
    out = []
    for pid in np.unique(phase[phase >= 0]):
        rows = np.flatnonzero(phase == pid)
        if strategy == "consecutive":
            ok = np.diff(frame[rows]) == 1
            out.append(np.c_[rows[:-1][ok], rows[1:][ok]])
        elif strategy == "anchored":
            out.append(np.c_[np.full(rows.size, rows[0]), rows])
        else:
            a, b = np.triu_indices(rows.size, 1)
            ok = time_s[rows[b]] - time_s[rows[a]] <= max_span_s + 1e-9
            out.append(np.c_[rows[a[ok]], rows[b[ok]]])
    return np.vstack(out).astype(int) if out else np.zeros((0, 2), int)


def table(foot, phase, frame, time_s, q, joint_names: Sequence[str], T_world_camera, idx: np.ndarray
          ) -> pd.DataFrame:
    """The pairs table for index pairs ``idx`` into per-frame arrays."""
    a, b = idx[:, 0], idx[:, 1]
    Ta, Tb = T_world_camera[a], T_world_camera[b]
    dg = np.linalg.inv(Ta) @ Tb
    # exact rigid inverse: R^T, -R^T p (np.linalg.inv of a pose is accurate to ~1e-16 too, but keep it rigid)
    Rt = np.transpose(Ta[:, :3, :3], (0, 2, 1))
    dg[:, :3, :3] = Rt @ Tb[:, :3, :3]
    dg[:, :3, 3] = np.einsum("nij,nj->ni", Rt, Tb[:, :3, 3] - Ta[:, :3, 3])
    cols = {
        "foot": np.asarray(foot)[a].astype(str),
        "phase": np.asarray(phase)[a].astype(np.int64),
        "frame_a": np.asarray(frame)[a].astype(np.int64),
        "frame_b": np.asarray(frame)[b].astype(np.int64),
        "t_a_s": np.asarray(time_s)[a],
        "t_b_s": np.asarray(time_s)[b],
    }
    for k, j in enumerate(joint_names):
        cols[f"q_a.{j}"] = q[a, k]
    for k, j in enumerate(joint_names):
        cols[f"q_b.{j}"] = q[b, k]
    flat = np.c_[dg[:, :3, :3].reshape(-1, 9), dg[:, :3, 3]]
    for k, c in enumerate(DG_COLUMNS):
        cols[c] = flat[:, k]
    return pd.DataFrame(cols)


ODOMETRY = ("increment", "pose")


def weights(pairs: pd.DataFrame, odometry: str = "increment", foot: str | None = None) -> np.ndarray:
    """Per-pair weights for the solver: frame-to-frame odometry (``increment``) accumulates one increment's
    noise per frame step, so a pair k frames apart weighs 1/k; keyframe or map-based odometry (``pose``) has
    the same noise at any span, weight 1.

    >>> weights(pd.DataFrame({"frame_a": [0, 0, 3], "frame_b": [1, 4, 5]}))
    array([1.  , 0.25, 0.5 ])
    """
    if odometry not in ODOMETRY:
        raise InputError(f"unknown odometry noise model {odometry!r}; use increment or pose")
    df = pairs if foot is None else pairs[pairs.foot == foot]
    k = (df.frame_b - df.frame_a).to_numpy(float)
    if odometry == "pose":
        return np.ones(len(df))
    if np.any(k <= 0):  # anchored pairs: a phase's first frame with itself
        raise InputError("anchored pairs model per-pose odometry noise: add --odometry pose (for noise that "
                         "accumulates per increment use --pairs consecutive or span)")
    return 1.0 / k


def groups(pairs: pd.DataFrame, foot: str | None = None) -> np.ndarray:
    """Group id per pair for the anchored model: pairs of one phase share one unknown sole pose."""
    df = pairs if foot is None else pairs[pairs.foot == foot]
    return df.phase.to_numpy(np.int64)


def observations(wd: "WalkingData", model, odometry: str = "increment"):
    """The solver's :class:`poecal.solve.Observations` of both feet from the walking pipeline's pairs: arrays,
    weights for the odometry's noise model and, for anchored pairs, the groups (support phases)."""
    from .solve import Observations

    feet = ("left", "right")
    anchored = wd.summary.get("strategy") == "anchored"
    return Observations({f: arrays(wd.pairs, model.chains[f].joint_names, f) for f in feet},
                        {f: weights(wd.pairs, odometry, f) for f in feet},
                        {f: groups(wd.pairs, f) for f in feet} if anchored else None)


def arrays(pairs: pd.DataFrame, joint_names: Sequence[str], foot: str | None = None):
    """(q_a (N, n), q_b (N, n), dg (N, 4, 4)) for one chain's joints, optionally one foot's pairs."""
    df = pairs if foot is None else pairs[pairs.foot == foot]
    missing = [j for j in joint_names if f"q_a.{j}" not in df.columns]
    if missing:
        raise InputError(f"pairs table has no columns for joints {missing}; rebuild the pairs for this robot")
    qa = df[[f"q_a.{j}" for j in joint_names]].to_numpy(float)
    qb = df[[f"q_b.{j}" for j in joint_names]].to_numpy(float)
    dg = np.tile(np.eye(4), (len(df), 1, 1))
    flat = df[list(DG_COLUMNS)].to_numpy(float)
    dg[:, :3, :3] = flat[:, :9].reshape(-1, 3, 3)
    dg[:, :3, 3] = flat[:, 9:]
    return qa, qb, dg


@dataclass(frozen=True, eq=False)
class WalkingData:
    """What the walking pipeline kept, and the account of what it dropped and why."""

    pairs: pd.DataFrame
    frames: pd.DataFrame  # one row per synchronised camera frame: time, foot, phase, heights
    summary: dict = field(default_factory=dict)


def walking_pairs(
    joints: JointLog,
    poses: PoseLog,
    left_sole_pelvis: Chain,
    right_sole_pelvis: Chain,
    epsilon_m: float = support_mod.DEFAULT_EPSILON_M,
    strategy: str = "consecutive",
    max_span_s: float = 0.5,
    interpolation: str = "cubic",
    bandwidth_s: float | None = None,
    clock_offset_s: float = 0.0,
    contacts: tuple[str, str] | None = None,
    contact_threshold: float = 0.5,
    min_phase_s: float = 0.0,
    margin_s: float = 0.0,
) -> WalkingData:
    """Logs -> synchronised frames -> support phases -> pairs (paper sections II-A, II-B)."""
    t_cam = poses.time_s
    lo, hi = joints.time_s[0], joints.time_s[-1]
    if t_cam[-1] + clock_offset_s < lo or t_cam[0] + clock_offset_s > hi:
        raise InputError(
            f"{poses.path}: camera times {t_cam[0]:.3f}..{t_cam[-1]:.3f} s (offset {clock_offset_s} s) do not overlap "
            f"the joint log {joints.path} ({lo:.3f}..{hi:.3f} s); check the clocks or pass --clock-offset")
    synced = sync_mod.synchronise(joints, t_cam, interpolation, bandwidth_s, clock_offset_s)
    if synced.frame.size < 2:
        raise InputError(f"{poses.path}: only {synced.frame.size} camera frame(s) fall inside the joint log; "
                         "check the clocks (--clock-offset) or the files")
    names = list(joints.joint_names)

    def cols(chain):
        missing = [j for j in chain.joint_names if j not in names]
        if missing:
            raise InputError(f"{joints.path}: joints {missing} of chain {chain.name!r} are not in the joint log")
        return synced.q[:, [names.index(j) for j in chain.joint_names]]

    contact_values = None
    if contacts is not None:
        sig = [np.asarray(joints.signals[c], float) for c in contacts]
        # contacts at camera times: nearest joint sample before (a contact flag is not interpolated)
        i = np.clip(np.searchsorted(joints.time_s, synced.time_s + clock_offset_s, side="right") - 1, 0, None)
        contact_values = (sig[0][i], sig[1][i])
    sup = support_mod.detect(left_sole_pelvis, right_sole_pelvis, cols(left_sole_pelvis), cols(right_sole_pelvis),
                             synced.time_s, synced.frame, epsilon_m, contact_values, contact_threshold,
                             min_phase_s, margin_s)
    idx = frame_pairs(sup.phase, synced.frame, synced.time_s, strategy, max_span_s)
    pairs = table(sup.foot, sup.phase, synced.frame, synced.time_s, synced.q, names,
                  poses.T_world_camera[synced.frame], idx)
    frames = pd.DataFrame({"frame": synced.frame, "t_s": synced.time_s, "foot": sup.foot.astype(str),
                           "phase": sup.phase, "z_left_m": sup.z_left_m, "z_right_m": sup.z_right_m})
    used = sup.phase >= 0
    summary = {
        "joint_samples": int(joints.time_s.size),
        "camera_frames": int(t_cam.size),
        "dropped_outside_joint_log": synced.dropped_outside,
        "dropped_in_joint_gap": synced.dropped_gap,
        "dropped_double_support": int((sup.foot == support_mod.DOUBLE).sum()),
        "dropped_short_phase": sup.dropped_short,
        "dropped_switch_margin": sup.dropped_margin,
        "frames_used": int(used.sum()),
        "phases": {f: int(np.unique(sup.phase[used & (sup.foot == f)]).size)
                   for f in (support_mod.LEFT, support_mod.RIGHT)},
        "pairs": {f: int((pairs.foot == f).sum()) for f in (support_mod.LEFT, support_mod.RIGHT)},
        "strategy": strategy,
        "ignored_columns": list(joints.ignored_columns),
    }
    return WalkingData(pairs, frames, summary)
