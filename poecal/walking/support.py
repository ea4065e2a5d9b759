"""Support foot detection (paper eq. 1): the support sole is the one farther below the pelvis.

At each camera frame, with the nominal kinematics, ``Z_left`` / ``Z_right`` is the height of the pelvis above
the left / right sole (in the sole frame). Left support if ``Z_left - Z_right > eps``, right if
``< -eps``; otherwise double support, which is dropped. Contact signals, when given, override the geometric
rule. Phases shorter than ``min_phase_s`` are dropped, and so are frames within ``margin_s`` of a support
switch.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..geometry.chain import Chain
from ..options import DEFAULT_EPSILON_M

__all__ = ["Support", "pelvis_heights", "classify", "from_contacts", "phases", "detect"]

LEFT, RIGHT, DOUBLE = "left", "right", "double"


@dataclass(frozen=True, eq=False)
class Support:
    """Per camera frame: foot label, phase id (-1 for dropped frames) and the heights used."""

    foot: np.ndarray  # str: left / right / double
    phase: np.ndarray  # int, -1 where not used
    z_left_m: np.ndarray
    z_right_m: np.ndarray
    dropped_short: int
    dropped_margin: int


def pelvis_heights(left_sole_pelvis: Chain, right_sole_pelvis: Chain, q_left, q_right) -> tuple:
    """Heights (M,) of the pelvis above each sole with the chains' nominal parameters."""
    z_l = left_sole_pelvis.fk(np.atleast_2d(q_left))[:, 2, 3]
    z_r = right_sole_pelvis.fk(np.atleast_2d(q_right))[:, 2, 3]
    return z_l, z_r


def classify(z_left_m, z_right_m, epsilon_m: float = DEFAULT_EPSILON_M) -> np.ndarray:
    """Eq. 1.

    >>> classify(np.array([0.80, 0.75, 0.70]), np.array([0.70, 0.74, 0.80]))
    array(['left', 'double', 'right'], dtype='<U6')
    """
    d = np.asarray(z_left_m) - np.asarray(z_right_m)
    return np.where(d > epsilon_m, LEFT, np.where(d < -epsilon_m, RIGHT, DOUBLE))


def from_contacts(contact_left, contact_right, threshold: float = 0.5) -> np.ndarray:
    """Support from contact signals (booleans, or forces compared with ``threshold``): one foot in contact."""
    cl = np.asarray(contact_left, float) > threshold
    cr = np.asarray(contact_right, float) > threshold
    return np.where(cl & ~cr, LEFT, np.where(cr & ~cl, RIGHT, DOUBLE))


def phases(foot: np.ndarray, time_s: np.ndarray, frame: np.ndarray | None = None,
           min_phase_s: float = 0.0, margin_s: float = 0.0) -> tuple[np.ndarray, int, int]:
    """Phase ids of consecutive single-support runs (-1 elsewhere), after the duration and margin rules.

    A run also ends where camera frames are missing (``frame`` indices not consecutive).

    >>> f = np.array(["left"] * 3 + ["double"] + ["right"] * 2)
    >>> phases(f, np.arange(6) * 0.1)[0]
    array([ 0,  0,  0, -1,  1,  1])
    """
    foot = np.asarray(foot)
    n = foot.size
    time_s = np.asarray(time_s, float)
    frame = np.arange(n) if frame is None else np.asarray(frame)
    ids = np.full(n, -1)
    if n == 0:
        return ids, 0, 0
    starts = np.ones(n, bool)
    starts[1:] = (foot[1:] != foot[:-1]) | (np.diff(frame) != 1)
    run = np.cumsum(starts) - 1
    first = np.flatnonzero(starts)
    last = np.r_[first[1:] - 1, n - 1]
    t0, t1 = time_s[first][run], time_s[last][run]  # each frame's run start and end time
    single = foot != DOUBLE
    long_enough = (time_s[last] - time_s[first] >= min_phase_s)[run]
    short = int((single & ~long_enough).sum())
    inner = single & long_enough & (time_s >= t0 + margin_s) & (time_s <= t1 - margin_s)
    margin = int((single & long_enough & ~inner).sum())
    kept_runs = np.unique(run[inner])
    ids[inner] = np.searchsorted(kept_runs, run[inner])
    return ids, short, margin


def detect(
    left_sole_pelvis: Chain,
    right_sole_pelvis: Chain,
    q_left,
    q_right,
    time_s,
    frame=None,
    epsilon_m: float = DEFAULT_EPSILON_M,
    contacts: tuple | None = None,
    contact_threshold: float = 0.5,
    min_phase_s: float = 0.0,
    margin_s: float = 0.0,
) -> Support:
    """Support label and phase per frame: the geometric rule, or contact signals if given."""
    z_l, z_r = pelvis_heights(left_sole_pelvis, right_sole_pelvis, q_left, q_right)
    foot = classify(z_l, z_r, epsilon_m) if contacts is None else from_contacts(*contacts, contact_threshold)
    ids, short, margin = phases(foot, np.asarray(time_s, float), frame, min_phase_s, margin_s)
    return Support(foot, ids, z_l, z_r, short, margin)
