"""The odometry's noise as the walk shows it: the ratio of its rotation to its translation noise, its level, and
whether it looks per pose or per increment.

Within a single-support phase the residuals ``e_k`` of the increments between successive frames (measured against
the chain's prediction) change slowly where the model is wrong (a bent leg, a rolling sole) and from increment to
increment by the noise: their successive differences keep the noise and cancel the slow part. For per-increment
noise of std ``s`` (frame-to-frame odometry) the differences have the variance ``2 s^2``; for per-pose noise of
std ``s`` (keyframe, map-based, motion-capture odometry), ``6 s^2``. Either way their per-component size gives the
ratio of rotation to translation noise that weights the fit, which the stated ``--noise-std`` only guesses (poecal
re-estimates the overall level itself). The lag-1 correlation of the increments' residuals tells the two apart
where the noise dominates them: -0.5 for per-pose noise, 0 for per-increment (a slow model error pulls it up).

>>> import numpy as np
>>> from poecal.geometry import lie
>>> rng = np.random.default_rng(0)
>>> B = np.tile(np.eye(4), (400, 1, 1))
>>> A = np.stack([np.asarray(lie.exp(x)) for x in rng.normal(0, 1, (400, 6)) * np.r_[[2e-3] * 3, [1e-3] * 3]])
>>> shape = estimate(A, B, np.repeat(np.arange(8), 50))
>>> bool(1.8 < shape.ratio_rad_per_m < 2.2), shape.kind, bool(-0.6 < shape.lag1 < -0.4)
(True, 'pose', True)
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry import lie
from ..options import Settings

__all__ = ["RATIO_TOLERANCE", "NoiseShape", "estimate", "settle"]

#: The stated noise's ratio of rotation to translation is kept unless the walk's is more than this factor off:
#: within it a least-squares fit weighted with the wrong ratio loses little, and the paper's cases stay as they are.
RATIO_TOLERANCE = 2.0


@dataclass(frozen=True)
class NoiseShape:
    """The noise the walk shows, from the successive differences of its residuals within each phase."""

    rot_rad: float  # per-component rms of the increments' residuals' successive differences, rotation
    trans_m: float  # translation
    lag1: float  # the increments' residuals' mean lag-1 correlation over the six components (-0.5 per pose, 0 per
    # increment)
    differences: int

    @property
    def ratio_rad_per_m(self) -> float:
        return self.rot_rad / self.trans_m if self.trans_m > 0 else float("inf")

    @property
    def kind(self) -> str:
        """``pose`` or ``increment``, whichever lag-1 correlation is nearer."""
        return "pose" if self.lag1 < -0.25 else "increment"

    def per_pose(self) -> tuple[float, float]:
        """``(rot_rad, trans_m)``: the noise's std per component if it is per pose (the differences have 6 times its
        variance)."""
        return self.rot_rad / np.sqrt(6.0), self.trans_m / np.sqrt(6.0)

    def to_json(self) -> dict:
        return {"difference_rms_mrad": self.rot_rad * 1e3, "difference_rms_mm": self.trans_m * 1e3,
                "ratio_mrad_per_mm": self.ratio_rad_per_m, "lag1_correlation": self.lag1, "looks": self.kind,
                "differences": self.differences}


def estimate(A: np.ndarray, B: np.ndarray, phase: np.ndarray) -> NoiseShape:
    """The noise shape of (N, 4, 4) measured motions ``A`` against predicted ``B``, each frame against its phase's
    first and in frame order within each ``phase``: from the increments between successive frames,
    ``e_k = log(dA_k dB_k^-1)`` (``dA_k = A_k^-1 A_{k+1}``), their successive differences (the ratio) and their
    lag-1 correlation (the kind)."""
    A, B, phase = np.asarray(A), np.asarray(B), np.asarray(phase)
    same = phase[1:] == phase[:-1]
    dA = np.linalg.inv(A[:-1][same]) @ A[1:][same]
    dB = np.linalg.inv(B[:-1][same]) @ B[1:][same]
    e = np.asarray(lie.log(dA @ np.linalg.inv(dB))).reshape(-1, 6)
    e_phase = phase[1:][same]
    follows = e_phase[1:] == e_phase[:-1]  # successive increments within one phase
    d = np.diff(e, axis=0)[follows]
    if d.shape[0] < 3:
        return NoiseShape(float("nan"), float("nan"), float("nan"), int(d.shape[0]))
    rms = np.sqrt((d ** 2).mean(axis=0))
    x, y = e[:-1][follows], e[1:][follows]
    x, y = x - x.mean(axis=0), y - y.mean(axis=0)
    lag1 = (x * y).sum(axis=0) / np.sqrt((x * x).sum(axis=0) * (y * y).sum(axis=0) + 1e-300)
    return NoiseShape(float(rms[:3].mean()), float(rms[3:].mean()), float(lag1.mean()), int(d.shape[0]))


def settle(settings: Settings, shape: NoiseShape) -> tuple[Settings, bool]:
    """``(settings, changed)``: the stated noise with its rotation std set to the walk's ratio where the walk's
    ratio is more than :data:`RATIO_TOLERANCE` from the stated one (the translation std, and so the level
    poecal re-estimates anyway, kept)."""
    stated = settings.sigma_rot_rad / settings.sigma_trans_m
    found = shape.ratio_rad_per_m
    if not np.isfinite(found) or found <= 0 or max(found / stated, stated / found) <= RATIO_TOLERANCE:
        return settings, False
    return replace(settings, sigma_rot_rad=settings.sigma_trans_m * found), True
