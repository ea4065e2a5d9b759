"""What the fit leaves: its residuals against the noise the walk itself shows, and where they are.

The noise level is the walk's own (:mod:`poecal.estimation.noise_shape`: the successive differences of the
increments' residuals within each phase keep the noise and cancel a slow model error), not the stated one; a pair
spanning ``k`` frames of per-increment noise has ``sqrt(k)`` times an increment's, of per-pose noise ``sqrt(2)``
times a pose's. Each pair's residual in those units is split by cause: the single-support phases whose support
sole moved (:mod:`poecal.estimation.sole_motion`) and the others; and the whole into its steady part within each
phase (a model error: a bent leg the fit did not explain, a sole's steady turn) and what varies from pair to pair
(the noise, and a model error that changes within the stance); white noise alone leaves each phase's mean
``phases / pairs`` of it. Residuals at 1x the noise with no more steady part than that: the model explains the walk.

>>> import numpy as np
>>> u = np.r_[np.full(50, 3.0), np.random.default_rng(0).normal(0, 1, 50)][:, None] * np.ones((1, 6))
>>> round(steady_share(u, np.repeat([0, 1], 50)), 2)
0.92
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from . import noise_shape as noise_mod
from . import solve
from .pipeline import Prepared, phase_motions
from .problem import Problem

__all__ = ["Remaining", "unit_noise", "pair_noise", "steady_share", "remaining"]


@dataclass(frozen=True)
class Remaining:
    """The residuals after the fit in units of the noise the walk shows, overall and by cause."""

    noise_rot_mrad: float  # the walk's noise per increment (or per pose), rotation component
    noise_trans_mm: float
    looks: str  # increment | pose
    over_noise: float  # rms of the pairs' residuals over their noise (1: explained)
    steady_share: float  # of the squared residuals, the share that is each phase's steady part
    noise_steady_share: float  # ... what white noise alone would give (phases / pairs)
    causes: tuple  # (cause, pairs, share of the squared residuals, rms over the noise)

    def to_json(self) -> dict:
        return {"noise_rot_mrad": self.noise_rot_mrad, "noise_trans_mm": self.noise_trans_mm, "looks": self.looks,
                "over_noise": self.over_noise, "steady_share": self.steady_share,
                "noise_steady_share": self.noise_steady_share,
                "by_cause": [{"cause": c, "pairs": n, "share": s, "over_noise": x} for c, n, s, x in self.causes]}

    def describe(self) -> str:
        parts = [f"{c} ({n} pairs): {s:.0%} of it, {x:.2g}x the noise there" for c, n, s, x in self.causes if n]
        return (f"residuals {self.over_noise:.3g}x the noise the walk shows ({self.noise_trans_mm:.3g} mm, "
                f"{self.noise_rot_mrad:.3g} mrad per {self.looks}); " + "; ".join(parts)
                + f"; {self.steady_share:.0%} of it steady within a phase (white noise alone: "
                  f"{self.noise_steady_share:.0%}; the rest is what the model misses)")


def unit_noise(shape: noise_mod.NoiseShape) -> tuple[float, float]:
    """``(rot_rad, trans_m)``: the std per component of one increment's noise, or of one pose's if it looks per
    pose (the differences of white increments' residuals have twice their variance, of poses' six times)."""
    if shape.kind == "pose":
        return shape.per_pose()
    return shape.rot_rad / np.sqrt(2.0), shape.trans_m / np.sqrt(2.0)


def pair_noise(shape: noise_mod.NoiseShape, span: np.ndarray) -> np.ndarray:
    """(N, 6) the noise std of pairs spanning ``span`` frames, per component, as the walk shows it."""
    rot, trans = unit_noise(shape)
    k = np.full(np.shape(span), 2.0) if shape.kind == "pose" else np.maximum(np.asarray(span, float), 1.0)
    return np.sqrt(k)[:, None] * np.r_[[rot] * 3, [trans] * 3][None, :]


def steady_share(u: np.ndarray, phase: np.ndarray) -> float:
    """Of ``sum |u|^2`` (``u`` (N, 6)), the share of each phase's mean (its steady part)."""
    total = float((u ** 2).sum())
    if total == 0:
        return 0.0
    _, index, counts = np.unique(phase, return_inverse=True, return_counts=True)
    means = np.zeros((counts.size, u.shape[1]))
    np.add.at(means, index, u)
    means /= counts[:, None]
    return float((counts[:, None] * means ** 2).sum() / total)


def remaining(prep: Prepared, params: np.ndarray, settings: solve.Settings, moved_phases: set,
              shape: noise_mod.NoiseShape | None = None) -> Remaining | None:
    """The :class:`Remaining` of the links' ``params`` on ``prep``'s pairs, ``moved_phases`` the phases whose sole
    moved; None where the walk shows no noise level (too few frames)."""
    if shape is None:
        shape = noise_mod.estimate(*phase_motions(prep))
    if not (np.isfinite(shape.rot_rad) and np.isfinite(shape.trans_m)) or shape.rot_rad <= 0 or shape.trans_m <= 0:
        return None
    prob = Problem.build(prep.model, prep.observations, settings.sigma_rot_rad, settings.sigma_trans_m, None,
                         settings.compiled)
    res = prob.residuals(np.asarray(params, float)[:prep.model.n_params], prob.workspace())
    t = prep.walking.pairs
    u, phase = [], []
    for foot in res:
        sel = t.of_foot(foot)
        u.append(res[foot] / pair_noise(shape, sel.frame_b - sel.frame_a))
        phase.append(sel.phase)
    u, phase = np.concatenate(u), np.concatenate(phase)
    keep = np.isfinite(u).all(axis=1)
    u, phase = u[keep], phase[keep]
    if not len(u):
        return None
    total = float((u ** 2).sum())
    moved = np.isin(phase, list(moved_phases))
    causes = []
    for label, m in ((f"the {len(set(phase[moved]))} single-support phases whose sole moved", moved),
                     ("the phases whose sole stayed put", ~moved)):
        n = int(m.sum())
        causes.append((label, n, float((u[m] ** 2).sum() / total) if total > 0 else 0.0,
                       float(np.sqrt((u[m] ** 2).mean())) if n else float("nan")))
    rot, trans = unit_noise(shape)
    return Remaining(rot * 1e3, trans * 1e3, shape.kind, float(np.sqrt((u ** 2).mean())), steady_share(u, phase),
                     np.unique(phase).size / len(u), tuple(causes))
