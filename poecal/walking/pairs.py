"""Measurement pairs ``(q_a, q_b, dg_ab)`` from a walking log, per support phase.

Strategies:
- ``consecutive`` (the paper's): frames k, k+1 of one phase. Right for frame-to-frame odometry whose error
  accumulates per increment; but 1/30 s apart the joints move ~0.01 rad, so each pair carries little signal.
- ``span``: every pair of frames of one phase at most ``max_span_s`` apart. Right for keyframe odometry or
  lidar odometry whose pose error does not accumulate within a step: long baselines amplify noise far less.
- ``anchored``: every frame of one phase against the phase's first frame, ``(first, k)`` for all k including
  the first itself (``dg = I``). The solver fits these against one unknown pose of the support sole per phase
  (:class:`PairTable.groups`), which is the exact model of per-pose (keyframe, map-based, motion-capture)
  noise: each frame carries its own independent error, no pair shares one with another.

:class:`PairTable` owns the pairs' column format. As a table (Parquet) it has one row per pair: ``foot``,
``phase``, ``frame_a``, ``frame_b``, ``t_a_s``, ``t_b_s``, the joint angles ``q_a.<joint>`` / ``q_b.<joint>``
(rad, prismatic m) and the measured increment ``dg = T_a^-1 T_b`` as ``dg_r00 .. dg_r22`` and ``dg_x_m,
dg_y_m, dg_z_m``.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from typing import Mapping, Sequence

import numpy as np

from ..errors import InputError, PoecalWarning, option
from ..geometry.chain import Model
from ..options import ODOMETRY, STRATEGIES, PairOptions
from . import dropouts
from . import support as support_mod
from . import sync as sync_mod
from .data import JointLog, PoseLog

__all__ = ["DG_COLUMNS", "FEET", "frame_pairs", "relative_poses", "PairTable", "span_weights", "WalkingData",
           "dropped_frames", "pair_table", "paired_again", "walking_pairs"]

DG_COLUMNS = tuple(f"dg_r{i}{j}" for i in range(3) for j in range(3)) + ("dg_x_m", "dg_y_m", "dg_z_m")
FEET = (support_mod.LEFT, support_mod.RIGHT)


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
        raise InputError(f"unknown pair {option('strategy')} {strategy!r}; use one of {', '.join(STRATEGIES)}")
    phase = np.asarray(phase)
    used = np.flatnonzero(phase >= 0)
    if used.size == 0:
        return np.zeros((0, 2), int)
    order = used[np.argsort(phase[used], kind="stable")]
    ids = phase[order]
    starts = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    if strategy == "consecutive":
        same = (ids[1:] == ids[:-1]) & (np.diff(np.asarray(frame)[order]) == 1)
        return np.c_[order[:-1][same], order[1:][same]].astype(int)
    if strategy == "anchored":
        first = order[starts[np.searchsorted(starts, np.arange(order.size), side="right") - 1]]
        return np.c_[first, order].astype(int)
    out = []
    ends = np.r_[starts[1:], order.size]
    for a, b in zip(starts, ends):
        rows = order[a:b]
        i, j = np.triu_indices(rows.size, 1)
        ok = time_s[rows[j]] - time_s[rows[i]] <= max_span_s + 1e-9
        out.append(np.c_[rows[i[ok]], rows[j[ok]]])
    return np.vstack(out).astype(int) if out else np.zeros((0, 2), int)


def relative_poses(T_a: np.ndarray, T_b: np.ndarray) -> np.ndarray:
    """``T_a^-1 T_b`` of (N, 4, 4) rigid transforms, with the exact rigid inverse (R^T, -R^T p)."""
    Rt = np.transpose(T_a[:, :3, :3], (0, 2, 1))
    dg = np.tile(np.eye(4), (T_a.shape[0], 1, 1))
    dg[:, :3, :3] = Rt @ T_b[:, :3, :3]
    dg[:, :3, 3] = np.einsum("nij,nj->ni", Rt, T_b[:, :3, 3] - T_a[:, :3, 3])
    return dg


@dataclass(frozen=True, eq=False)
class PairTable:
    """Measurement pairs of a walk (see the module docstring for the table's column format)."""

    joint_names: tuple[str, ...]
    foot: np.ndarray  # (N,) str: left / right
    phase: np.ndarray  # (N,) int64
    frame_a: np.ndarray  # (N,) int64, camera frame index
    frame_b: np.ndarray
    t_a_s: np.ndarray  # (N,) camera clock
    t_b_s: np.ndarray
    q_a: np.ndarray  # (N, n) in joint_names order
    q_b: np.ndarray
    dg: np.ndarray  # (N, 4, 4) measured T_a^-1 T_b

    def __len__(self) -> int:
        return int(self.phase.shape[0])

    def select(self, rows) -> "PairTable":
        """The pairs at ``rows`` (indices or a boolean mask)."""
        return PairTable(self.joint_names, *(getattr(self, k)[rows] for k in
                                             ("foot", "phase", "frame_a", "frame_b", "t_a_s", "t_b_s", "q_a",
                                              "q_b", "dg")))

    def of_foot(self, foot: str) -> "PairTable":
        return self.select(self.foot == foot)

    def counts(self) -> dict[str, int]:
        return {f: int((self.foot == f).sum()) for f in FEET}

    def arrays(self, joint_names: Sequence[str]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q_a (N, n), q_b (N, n), dg (N, 4, 4)) for one chain's joints."""
        missing = [j for j in joint_names if j not in self.joint_names]
        if missing:
            raise InputError(f"the pairs have no values for joints {missing}; rebuild the pairs for this robot")
        cols = [self.joint_names.index(j) for j in joint_names]
        return self.q_a[:, cols], self.q_b[:, cols], self.dg

    def weights(self, odometry: str = "increment") -> np.ndarray:
        """Per-pair weights for the solver: frame-to-frame odometry (``increment``) accumulates one increment's
        noise per frame step, so a pair k frames apart weighs 1/k; keyframe or map-based odometry (``pose``)
        has the same noise at any span, weight 1."""
        return span_weights(self.frame_a, self.frame_b, odometry)

    def with_joint_values(self, q_a: np.ndarray, q_b: np.ndarray) -> "PairTable":
        """The same pairs with other joint values (e.g. interpolated again at another clock offset)."""
        return replace(self, q_a=np.asarray(q_a, float), q_b=np.asarray(q_b, float))

    def resynchronised(self, joints: JointLog, clock_offset_s: float, interpolation: str = "cubic",
                       bandwidth_s: float | None = None) -> "PairTable":
        """The joint angles interpolated again at the pairs' camera times shifted by ``clock_offset_s``."""
        if tuple(joints.joint_names) != self.joint_names:
            raise InputError("the joint log's joints differ from the pairs'; rebuild the pairs from this log")
        q_a = sync_mod.at_times(joints, self.t_a_s + clock_offset_s, interpolation, bandwidth_s)
        q_b = sync_mod.at_times(joints, self.t_b_s + clock_offset_s, interpolation, bandwidth_s)
        return self.with_joint_values(q_a, q_b)

    def columns(self) -> dict[str, np.ndarray]:
        """The table's columns, in order (the Parquet format of ``pairs.parquet``)."""
        cols = {"foot": self.foot.astype(str), "phase": self.phase.astype(np.int64),
                "frame_a": self.frame_a.astype(np.int64), "frame_b": self.frame_b.astype(np.int64),
                "t_a_s": self.t_a_s, "t_b_s": self.t_b_s}
        for k, j in enumerate(self.joint_names):
            cols[f"q_a.{j}"] = self.q_a[:, k]
        for k, j in enumerate(self.joint_names):
            cols[f"q_b.{j}"] = self.q_b[:, k]
        flat = np.c_[self.dg[:, :3, :3].reshape(-1, 9), self.dg[:, :3, 3]]
        for k, c in enumerate(DG_COLUMNS):
            cols[c] = flat[:, k]
        return cols

    @classmethod
    def from_columns(cls, cols: Mapping[str, np.ndarray], where: str = "pairs table") -> "PairTable":
        """Read the table back from its columns (e.g. a result folder's ``pairs.parquet``)."""
        need = ["foot", "phase", "frame_a", "frame_b", "t_a_s", "t_b_s", *DG_COLUMNS]
        missing = [c for c in need if c not in cols]
        if missing:
            raise InputError(f"{where}: missing columns {missing[:6]}; it was not written by poecal")
        names = tuple(c[4:] for c in cols if c.startswith("q_a."))
        n = len(np.asarray(cols["phase"]))
        dg = np.tile(np.eye(4), (n, 1, 1))
        flat = np.column_stack([np.asarray(cols[c], float) for c in DG_COLUMNS]).reshape(n, 12)
        dg[:, :3, :3] = flat[:, :9].reshape(-1, 3, 3)
        dg[:, :3, 3] = flat[:, 9:]

        def q(end):
            return np.column_stack([np.asarray(cols[f"q_{end}.{j}"], float) for j in names]) if names else \
                np.zeros((n, 0))

        return cls(names, np.asarray(cols["foot"]).astype(str), np.asarray(cols["phase"], np.int64),
                   np.asarray(cols["frame_a"], np.int64), np.asarray(cols["frame_b"], np.int64),
                   np.asarray(cols["t_a_s"], float), np.asarray(cols["t_b_s"], float), q("a"), q("b"), dg)


def span_weights(frame_a: np.ndarray, frame_b: np.ndarray, odometry: str = "increment") -> np.ndarray:
    """1/k for pairs k frames apart under increment noise, 1 under per-pose noise.

    >>> span_weights(np.array([0, 0, 3]), np.array([1, 4, 5]))
    array([1.  , 0.25, 0.5 ])
    """
    if odometry not in ODOMETRY:
        raise InputError(f"unknown {option('odometry')} noise model {odometry!r}; use increment or pose")
    k = (np.asarray(frame_b) - np.asarray(frame_a)).astype(float)
    if odometry == "pose":
        return np.ones(k.size)
    if np.any(k <= 0):  # anchored pairs: a phase's first frame with itself
        raise InputError(f"anchored pairs model per-pose odometry noise: set {option('odometry', 'pose')}")
    return 1.0 / k


@dataclass(frozen=True, eq=False)
class WalkingData:
    """What the walking pipeline kept, and the account of what it dropped and why."""

    pairs: PairTable
    frames: dict  # one entry per synchronised camera frame: frame, t_s, foot, phase, z_left_m, z_right_m
    summary: dict = field(default_factory=dict)
    options: PairOptions = PairOptions()


def dropped_frames(joints: JointLog, poses: PoseLog, synced, o: PairOptions, q_support: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray, list[dict]]:
    """(frozen, stuck, found): the synchronised frames whose camera position repeats the previous one while the
    support leg's joints (``q_support``, per frame) move, those whose joint values come from a stuck encoder
    (:mod:`poecal.walking.dropouts`), and one record per dropout, each also said as a warning."""
    T = poses.T_world_camera[synced.frame]
    frozen = dropouts.frozen_increments(T, q_support)
    found = []
    # said once per span of repeated positions (a loss across double support is one loss)
    repeated = np.r_[False, np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1) < dropouts.FROZEN_M]
    for a, b in dropouts.runs(repeated):
        if frozen[a:b].any():
            found.append({"kind": "frozen camera", "t_start_s": float(synced.time_s[a - 1]),
                          "t_end_s": float(synced.time_s[b - 1]), "frames": int(frozen[a:b].sum())})
    t = joints.time_s
    period = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    reach = 4 * period + (4 * (o.bandwidth_s or 2 * period) if o.interpolation == "kernel" else 0.0)
    t_joint = synced.time_s + o.clock_offset_s
    stuck = np.zeros(synced.frame.size, bool)
    for run in dropouts.stuck_runs(t, joints.q, joints.joint_names):
        hit = (t_joint >= t[run.start] - reach) & (t_joint <= t[min(run.stop, t.size - 1)] + reach)
        stuck |= hit
        found.append({"kind": "stuck encoder", "joint": run.joint, "t_start_s": float(t[run.start]),
                      "t_end_s": float(t[run.stop - 1]), "frames": int(hit.sum())})
    for d in found:
        what = (f"camera poses frozen from {d['t_start_s']:.2f} to {d['t_end_s']:.2f} s while the joints moved "
                "(the odometry lost tracking?)" if d["kind"] == "frozen camera" else
                f"joint {d['joint']!r} stuck at one value from {d['t_start_s']:.2f} to {d['t_end_s']:.2f} s while "
                "the others moved, then jumped (a stuck encoder?)")
        warnings.warn(f"{poses.path if d['kind'] == 'frozen camera' else joints.path}: {what}; its {d['frames']} "
                      "camera frame(s) dropped", PoecalWarning, stacklevel=3)
    return frozen, stuck, found


def pair_table(names: tuple[str, ...], synced, foot: np.ndarray, phase: np.ndarray, poses: PoseLog,
               o: PairOptions) -> PairTable:
    """The pairs of ``o.strategy`` between the synchronised frames ``synced`` of each single-support ``phase``."""
    idx = frame_pairs(phase, synced.frame, synced.time_s, o.strategy, o.max_span_s)
    a, b = idx[:, 0], idx[:, 1]
    T = poses.T_world_camera[synced.frame]
    dg = relative_poses(T[a], T[b])
    if o.odometry_scale != 1.0:  # translations in the robot's metres (scaling them is exact: an automorphism)
        dg[:, :3, 3] /= o.odometry_scale
    return PairTable(names, foot[a].astype(str), phase[a].astype(np.int64), synced.frame[a].astype(np.int64),
                     synced.frame[b].astype(np.int64), synced.time_s[a], synced.time_s[b], synced.q[a], synced.q[b],
                     dg)


def paired_again(walking: WalkingData, joints: JointLog, poses: PoseLog, options: PairOptions) -> PairTable:
    """``walking``'s frames paired again under ``options`` (another strategy or odometry), keeping the support
    phases and the dropped frames it found: the logs synchronised again, the support not detected again."""
    o = options
    synced = sync_mod.synchronise(joints, poses.time_s, o.interpolation, o.bandwidth_s, o.clock_offset_s)
    fr = walking.frames
    if not np.array_equal(synced.frame, fr["frame"]):
        raise ValueError("paired_again: these logs and options synchronise other frames than the walk's")
    return pair_table(tuple(joints.joint_names), synced, np.asarray(fr["foot"]), np.asarray(fr["phase"]), poses, o)


def walking_pairs(joints: JointLog, poses: PoseLog, support: Model, options: PairOptions = PairOptions()
                  ) -> WalkingData:
    """Logs -> synchronised frames -> support phases -> pairs (paper sections II-A, II-B).

    ``support`` has the chains ``left`` and ``right``, each sole -> pelvis (:attr:`poecal.geometry.robot.Robot.support`).
    """
    o = options
    t_cam = poses.time_s
    lo, hi = joints.time_s[0], joints.time_s[-1]
    if t_cam[-1] + o.clock_offset_s < lo or t_cam[0] + o.clock_offset_s > hi:
        raise InputError(
            f"{poses.path}: camera times {t_cam[0]:.3f}..{t_cam[-1]:.3f} s ({option('clock_offset_s')} "
            f"{o.clock_offset_s} s) do not overlap the joint log {joints.path} ({lo:.3f}..{hi:.3f} s); check that "
            f"both use one clock and unit, or give the camera's lag with {option('clock_offset_s')}")
    synced = sync_mod.synchronise(joints, t_cam, o.interpolation, o.bandwidth_s, o.clock_offset_s)
    if synced.frame.size < 2:
        raise InputError(f"{poses.path}: only {synced.frame.size} camera frame(s) fall inside the joint log; "
                         f"check the clocks ({option('clock_offset_s')}) or the files")
    names = list(joints.joint_names)
    left, right = support.chains["left"], support.chains["right"]

    def cols(chain):
        missing = [j for j in chain.joint_names if j not in names]
        if missing:
            raise InputError(f"{joints.path}: joints {missing} of chain {chain.name!r} are not in the joint log")
        return synced.q[:, [names.index(j) for j in chain.joint_names]]

    contact_values = None
    if o.contacts is not None:
        for c in o.contacts:
            if c not in joints.signals:
                raise InputError(f"{joints.path}: contact column {c!r} was not read; name it in "
                                 f"{option('contacts')}")
        sig = [np.asarray(joints.signals[c], float) for c in o.contacts]
        # contacts at camera times: the nearest joint sample before (a contact flag is not interpolated)
        i = np.clip(np.searchsorted(joints.time_s, synced.time_s + o.clock_offset_s, side="right") - 1, 0, None)
        contact_values = (sig[0][i], sig[1][i])
    sup = support_mod.detect(left, right, cols(left), cols(right), synced.time_s, synced.frame, o.epsilon_m,
                             contact_values, o.contact_threshold, o.min_phase_s, o.margin_s)
    # the joints under the camera in each single-support frame: the support leg's (the swing leg may move under a
    # still camera, and may in double support too: a lifting foot); frames of double support are not used
    q_support = np.zeros((synced.frame.size, max(left.n_joints, right.n_joints)))
    for foot, chain in ((support_mod.LEFT, left), (support_mod.RIGHT, right)):
        on = sup.foot == foot
        q_support[on, :chain.n_joints] = cols(chain)[on]
    frozen, stuck, found = dropped_frames(joints, poses, synced, o, q_support)
    phase = dropouts.split_phases(sup.phase, frozen | stuck)
    if phase is not sup.phase:
        sup = replace(sup, phase=phase)
    table = pair_table(tuple(names), synced, sup.foot, sup.phase, poses, o)
    frames = {"frame": synced.frame.astype(np.int64), "t_s": synced.time_s, "foot": sup.foot.astype(str),
              "phase": sup.phase.astype(np.int64), "z_left_m": sup.z_left_m, "z_right_m": sup.z_right_m}
    used = sup.phase >= 0
    summary = {
        "joint_samples": int(joints.time_s.size),
        "camera_frames": int(t_cam.size),
        "dropped_outside_joint_log": synced.dropped_outside,
        "dropped_in_joint_gap": synced.dropped_gap,
        "dropped_double_support": int((sup.foot == support_mod.DOUBLE).sum()),
        "dropped_short_phase": sup.dropped_short,
        "dropped_switch_margin": sup.dropped_margin,
        "dropped_frozen_camera": int(frozen.sum()),
        "dropped_stuck_joint": int((stuck & ~frozen).sum()),
        "dropouts": found,
        "frames_used": int(used.sum()),
        "phases": {f: int(np.unique(sup.phase[used & (sup.foot == f)]).size) for f in FEET},
        "pairs": table.counts(),
        "strategy": o.strategy,
        "ignored_columns": list(joints.ignored_columns),
    }
    return WalkingData(table, frames, summary, o)
