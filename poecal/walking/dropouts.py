"""Sensor dropouts a walk shows by itself, found and named before any pair is formed.

- **Frozen odometry**: a visual odometry that loses tracking repeats its last pose (or its last position, when
  it still tracks rotation) while the robot walks on. A camera increment that is zero in translation (below
  :data:`FROZEN_M`, far below any real odometry's noise) while the support leg's joints move by more than
  :data:`MOVING_RAD` is such a frame (the swing leg alone may move under a camera that is really still). (A repeated rotation alone is not: a walk that keeps the pelvis level
  keeps a noise-free camera's rotation constant too, and the camera always travels while the joints move.)
- **Stuck encoders**: an encoder that stops updating holds its value while the other joints move, and jumps
  to the joint's real value when it recovers. A run of exactly repeated samples at least :data:`STUCK_MIN_S`
  long, during which other joints move, ended (or begun) by a step larger than :data:`JUMP_FACTOR` times the
  joint's own largest regular step, is such a run. A joint that is really held still (a hip yaw on a straight
  walk) resumes without a jump, so it is not mistaken for one.

Either way the frames are dropped (a robust loss would only down-weight them, and a stuck encoder otherwise
reads as a camera clock lag), the support phases split where they were, and what was found is named.

>>> q = np.c_[np.linspace(0, 1, 11), np.linspace(0, 2, 11)]
>>> q[3:8, 0] = q[3, 0]  # stuck from sample 3 to 7, then a jump back to the real value
>>> [(r.joint, r.start, r.stop) for r in stuck_runs(np.arange(11) * 0.1, q, ("a", "b"), min_s=0.3)]
[('a', 3, 8)]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FROZEN_M", "MOVING_RAD", "MIN_FROZEN_FRAMES", "STUCK_MIN_S", "JUMP_FACTOR", "StuckRun",
           "frozen_increments", "stuck_runs", "split_phases", "runs"]

#: A camera increment this small in translation (m) is a repeated position, not a measurement.
FROZEN_M = 1e-9
#: ... when the joints moved by more than this between the two frames (rad, prismatic m).
MOVING_RAD = 1e-4
#: ... for this many frames in a row at least: a noise-free camera can stand still for a frame while the support
#: leg turns through a posture that keeps it there (a planned motion's start); a lost odometry stays lost.
MIN_FROZEN_FRAMES = 3
#: A stuck encoder holds its value this long at least (s); shorter repeats are quantisation at low speed.
STUCK_MIN_S = 0.2
#: The step that ends (or begins) a stuck run is this many times the joint's largest step elsewhere.
JUMP_FACTOR = 3.0


@dataclass(frozen=True)
class StuckRun:
    """Samples ``start`` .. ``stop - 1`` of ``joint`` repeat one value (``stop`` is the recovering sample)."""

    joint: str
    start: int
    stop: int


def frozen_increments(T_world_camera: np.ndarray, q: np.ndarray, min_frames: int = MIN_FROZEN_FRAMES
                      ) -> np.ndarray:
    """Per synchronised frame k >= 1, True when its camera position repeats frame k-1's while the joints moved,
    in runs of at least ``min_frames`` (frame 0: False).

    >>> T = np.repeat(np.eye(4)[None], 5, 0); T[1, 0, 3] = 0.01; T[2:4] = T[1]; T[4, 0, 3] = 0.02
    >>> frozen_increments(T, np.arange(5.0)[:, None] / 10, min_frames=2).tolist()
    [False, False, True, True, False]
    """
    T = np.asarray(T_world_camera, float)
    if T.shape[0] < 2:
        return np.zeros(T.shape[0], bool)
    dp = np.linalg.norm(np.diff(T[:, :3, 3], axis=0), axis=1)
    moving = np.abs(np.diff(np.asarray(q, float), axis=0)).max(axis=1, initial=0.0) > MOVING_RAD
    frozen = np.r_[False, (dp < FROZEN_M) & moving]
    for a, b in runs(frozen):
        if b - a < min_frames:
            frozen[a:b] = False
    return frozen


def stuck_runs(time_s: np.ndarray, q: np.ndarray, joint_names, min_s: float = STUCK_MIN_S) -> list[StuckRun]:
    """The stuck runs of every joint of a joint log (module docstring)."""
    t = np.asarray(time_s, float)
    q = np.asarray(q, float)
    out = []
    if t.size < 3:
        return out
    step = np.abs(np.diff(q, axis=0))  # (N-1, n)
    for j, name in enumerate(joint_names):
        same = step[:, j] == 0.0
        if not same.any():
            continue
        edges = np.diff(np.r_[0, same.astype(np.int8), 0])
        starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)  # runs of equal steps [s, e)
        for s, e in zip(starts, ends):
            # samples s .. e repeat one value; sample e + 1 (if any) recovers
            if t[e] - t[s] < min_s:
                continue
            others = np.delete(step[s:e], j, axis=1)
            if others.size == 0 or others.max() <= MOVING_RAD / 10:
                continue  # the whole robot stood still: nothing to tell
            regular = np.r_[step[:s, j], step[e + 1:, j]] if e + 1 < step.shape[0] else step[:s, j]
            regular = regular[regular > 0]
            if regular.size == 0:
                continue
            limit = JUMP_FACTOR * float(np.percentile(regular, 99.5))
            jump_out = e < step.shape[0] and step[e, j] > limit
            jump_in = s > 0 and step[s - 1, j] > limit
            if jump_out or jump_in:
                out.append(StuckRun(str(name), int(s), int(e + 1)))
    return out


def split_phases(phase: np.ndarray, drop: np.ndarray) -> np.ndarray:
    """Phase labels with the ``drop`` frames removed (-1) and each phase split where they were, so that no pair
    spans a dropout; unchanged when nothing is dropped.

    >>> split_phases(np.array([0, 0, 0, 0, -1, 1, 1]), np.array([0, 1, 0, 0, 0, 0, 0], bool)).tolist()
    [0, -1, 1, 1, -1, 2, 2]
    """
    phase = np.asarray(phase)
    if not np.any(drop):
        return phase
    out = np.where(drop, -1, phase)
    valid = out >= 0
    start = valid & np.r_[True, (out[1:] != out[:-1]) | ~valid[:-1]]
    return np.where(valid, np.cumsum(start) - 1, -1).astype(phase.dtype)


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """``[start, stop)`` of each run of True.

    >>> runs(np.array([0, 1, 1, 0, 1], bool))
    [(1, 3), (4, 5)]
    """
    edges = np.diff(np.r_[0, np.asarray(mask, np.int8), 0])
    return list(zip(np.flatnonzero(edges == 1).tolist(), np.flatnonzero(edges == -1).tolist()))
