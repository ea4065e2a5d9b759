"""The odometry's scale: a monocular visual odometry, a stereo baseline or a lidar odometry a few per cent off
reports every camera translation ``s`` times the real one.

Relative poses alone cannot tell that from a robot uniformly larger than its URDF: scaling the odometry and every
link's translation (the ``v`` of each local-POE twist; revolute screws pass through their origin) by one factor
leaves every residual exactly as it was, because ``(R, t) -> (R, s t)`` is an automorphism of SE(3) that commutes
with ``exp``. So the data determine ``s`` only through the prior on the joint-origin deviations: a scale the legs
would absorb moves every link's translation by ``(s - 1)`` times its length, which the prior penalises. The
estimate is the maximum of the evidence (:mod:`poecal.estimation.prior`) over ``s``, its std from the
evidence's curvature, both in the odometry's own units (each candidate's translations divided by ``s`` and the
stated translation noise with them, so that the whitened residuals, and with them the evidences, are those of
the measured data).

What that buys is bounded by the robot itself: its own deformation projects onto the scale direction
(``<d_v, v_nominal> / |v_nominal|^2``; 1.9 % for the paper's Table I robot, -0.6 to 0.2 % for random
+-5 mm / +-10 mrad ones), and no estimator from these data can separate that share from the odometry's scale.
With the prior the data choose (about 6 mm) the std is about 1 % on a 15 s walk; a prior stated tighter, where
the robot's lengths are known better, determines the scale better (``studies/odometry_scale.py``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ..geometry.chain import Model
from ..options import ODOMETRY_SCALE_RANGE, Settings
from . import solve
from .problem import Observations

__all__ = ["SEARCH", "TOLERANCE", "SLOPE_SPAN", "ScaleEstimate", "scaled", "log_evidence", "length_norm", "estimate"]

#: The search: the evidence's maximum within this factor of the start, to this relative tolerance.
SEARCH = 1.25
TOLERANCE = 1e-3
#: The evidence's slopes either side of its maximum are measured at least this far from it (relative).
SLOPE_SPAN = 0.01


@dataclass(frozen=True)
class ScaleEstimate:
    """The odometry scale the evidence prefers, its std, and the evidences it was found from."""

    scale: float
    std: float
    scales: tuple[float, ...]
    log_evidence: tuple[float, ...]

    def to_json(self) -> dict:
        return {"scale": self.scale, "std": self.std, "profile": {"scale": list(self.scales),
                                                                   "log_evidence": list(self.log_evidence)}}


def scaled(walking, factor: float):
    """The walking data with every pair's camera translation divided by ``factor`` (the pairs' ``dg``)."""
    t = walking.pairs
    dg = t.dg.copy()
    dg[:, :3, 3] /= factor
    return replace(walking, pairs=replace(t, dg=dg))


def log_evidence(model: Model, walking, settings: Settings, factor: float) -> tuple[float, float]:
    """(evidence, prior std in metres) of the walk's pairs if the odometry's translations are ``factor`` times
    the real ones."""
    obs = Observations.from_walking(scaled(walking, factor), model)
    fit = solve.fit(model, obs, replace(settings, sigma_trans_m=settings.sigma_trans_m / factor))
    std = fit.extra.get("prior_std") or {}
    tau = std.get("metre_equivalent", std.get("translation", float("nan")))
    return float(fit.extra["log_evidence"]), float(tau)


def length_norm(model: Model) -> float:
    """``|v_nominal|``: the norm of the nominal translations of every link the walk sees (the scale direction).

    >>> from poecal import datasets
    >>> from poecal.geometry.robot import Robot
    >>> round(length_norm(Robot.load(datasets.robot_spec("dyros_jet")).model), 3)
    0.979
    """
    names = model.param_names
    v = np.array([n.rsplit(".", 1)[1].startswith("v") for n in names])
    return float(np.linalg.norm(np.where(v, model.nominal, 0.0)))


def estimate(model: Model, walking, settings: Settings, start: float = 1.0) -> ScaleEstimate:
    """The evidence's maximum over the odometry scale within a factor :data:`SEARCH` of ``start`` (golden-section
    search to :data:`TOLERANCE`). Its std adds two parts: how sharply the evidence falls either side (the scale
    at which it has dropped by 1/2, from the slopes the search measured) and what the data cannot separate from
    a robot uniformly larger than its URDF, the prior's std over the robot's length (module docstring). The
    evidence estimator only: a truncated fit has no evidence to compare."""
    if settings.estimator == "truncate":
        raise ValueError("the odometry scale is estimated through the prior: not with truncation (max_std)")
    lo = max(ODOMETRY_SCALE_RANGE[0], start / SEARCH)
    hi = min(ODOMETRY_SCALE_RANGE[1], start * SEARCH)
    seen: dict[float, tuple[float, float]] = {}

    def ev(s: float) -> float:
        if s not in seen:
            seen[s] = log_evidence(model, walking, settings, s)
        return seen[s][0]

    g = (np.sqrt(5) - 1) / 2
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    while b - a > TOLERANCE * start:
        if ev(c) > ev(d):
            b, d = d, c
            c = b - g * (b - a)
        else:
            a, c = c, d
            d = a + g * (b - a)
    best = max(seen, key=lambda s: seen[s][0])
    xs = np.array(sorted(seen))
    ys = np.array([seen[s][0] for s in xs])
    y_best = seen[best][0]
    # the evidence's fall either side, from the nearest probes at least SLOPE_SPAN away (nearer ones sit on the
    # rounded top)
    slopes = []
    for side in (xs < best * (1 - SLOPE_SPAN), xs > best * (1 + SLOPE_SPAN)):
        if side.any():
            i = np.flatnonzero(side)[-1] if xs[side][0] < best else np.flatnonzero(side)[0]
            slopes.append((y_best - ys[i]) / abs(best - xs[i]))
    fall = np.mean(slopes) if slopes else 0.0
    data_std = 0.5 / fall if fall > 0 else float("inf")
    prior_std = seen[best][1] / length_norm(model)
    std = float(np.hypot(data_std, prior_std))
    return ScaleEstimate(float(best), std, tuple(map(float, xs)), tuple(map(float, ys)))
