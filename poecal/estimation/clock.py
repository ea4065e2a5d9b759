"""The camera clock's lag behind the joint clock, estimated from the walk itself (``--clock-offset auto``)."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..errors import InputError, PoecalError, option
from ..options import DEFAULT_MAX_STD
from . import solve
from .pipeline import MIN_PAIRS, Prepared
from .problem import Observations

__all__ = ["DEFAULT_SEARCH_S", "ClockOffset", "resynchronised", "estimate_clock_offset", "HINT_PAIRS", "lag_hint"]

#: How far from the given lag the camera's lag is searched by default [s].
DEFAULT_SEARCH_S = 0.2


@dataclass(frozen=True, eq=False)
class ClockOffset:
    """An estimated camera clock lag behind the joint clock, its std, and the profile it was read from."""

    offset_s: float
    std_s: float
    profile: dict  # offset_s, cost: the calibrated cost at each offset tried


def resynchronised(prep: Prepared, offset_s: float, rows: np.ndarray) -> Observations:
    """The prepared pairs (rows of them) with the joint angles interpolated again at ``offset_s``."""
    o = prep.options
    t = prep.walking.pairs.select(rows).resynchronised(prep.joints, offset_s, o.interpolation, o.bandwidth_s)
    return Observations.from_walking(replace(prep.walking, pairs=t), prep.model)


def estimate_clock_offset(prep: Prepared, settings: solve.Settings, search_s: float = DEFAULT_SEARCH_S,
                          progress: Callable[[str], None] | None = None) -> ClockOffset:
    """The camera clock's lag that best explains the walk, within ``search_s`` of the prepared offset.

    The support phases and pairs of the prepared offset are kept fixed; at each offset tried the joint angles
    are interpolated again at the shifted camera times and the link twists fitted again (Gauss-Newton), so the
    profile ``cost(offset)`` is the calibration's own cost with the kinematics free: a ~10 ms grid, then a
    Brent's method around its minimum. The std is ``s / sqrt(cost'')`` with s the residuals' noise
    scale (the profile's curvature is the offset's information with the twists eliminated). A wrong offset
    biases every twist; the estimate needs the joints to move fast enough at the camera times (any walk does).
    """
    if not (np.isfinite(search_s) and search_s > 0):
        raise InputError(f"{option('clock_offset_search_s')} {search_s}: give a positive time in seconds")
    base = prep.options.clock_offset_s
    t = prep.joints.time_s
    pt = prep.walking.pairs
    rows = np.flatnonzero((pt.t_a_s + base - search_s >= t[0]) & (pt.t_b_s + base + search_s <= t[-1]))
    if rows.size < MIN_PAIRS:
        raise InputError(f"{prep.poses.path}: only {rows.size} pairs lie {search_s} s inside the joint log; "
                         "record a longer log or narrow the clock offset search")
    # the profile needs one consistent cost per offset, not the prior's scale chosen anew at each: truncated
    # Gauss-Newton (a few iterations) is enough, and several times cheaper than the evidence loop
    fit = replace(settings, solver="gn", bounds=None, adaptive_noise=False, prior=None,
                  max_std=settings.max_std if settings.max_std is not None else DEFAULT_MAX_STD)
    fits: dict[float, solve.Result] = {}

    def cost(delta: float) -> float:
        if delta not in fits:
            fits[delta] = solve.fit(prep.model, resynchronised(prep, base + delta, rows), fit)
        return fits[delta].cost_final

    say = progress or (lambda _m: None)
    say(f"clock offset: searching {base - search_s:+.3f} .. {base + search_s:+.3f} s on {rows.size} pairs")
    grid = np.linspace(-search_s, search_s, max(5, int(round(2 * search_s / 0.01)) + 1))  # ~10 ms apart
    costs = np.array([cost(float(d)) for d in grid])
    k = int(np.argmin(costs))
    if k in (0, grid.size - 1):
        raise InputError(f"clock offset: the best fit lies at the edge of the search ({base + grid[k]:+.3f} s); "
                         f"give {option('clock_offset_s')} near the camera's lag and search again, or check the logs")
    import scipy.optimize  # here only: the default path never pays for importing scipy

    best = scipy.optimize.minimize_scalar(cost, bounds=(grid[k - 1], grid[k + 1]), method="bounded",
                                          options={"xatol": 1e-6})
    d, h = float(best.x), 1e-3
    curvature = (cost(d + h) - 2 * cost(d) + cost(d - h)) / h**2
    if not curvature > 0:
        raise InputError(f"clock offset: the calibrated cost does not rise around {base + d:+.4f} s, so the walk "
                         f"does not determine the camera's lag; give {option('clock_offset_s')} in seconds")
    # the residuals' own noise scale: reduced chi-square at the optimum (6 rows per pair)
    dof = max(6 * rows.size - fits[d].identifiability.rank - 1, 1)
    std = float(np.sqrt(2 * fits[d].cost_final / dof)) / float(np.sqrt(curvature))
    tried = sorted((k, f.cost_final) for k, f in fits.items())
    profile = {"offset_s": np.array([k for k, _ in tried]) + base, "cost": np.array([c for _, c in tried])}
    return ClockOffset(base + d, std, profile)


#: At most this many pairs (evenly spaced) for the lag check of every calibration: it must stay cheap.
HINT_PAIRS = 2000


def lag_hint(prep: Prepared, settings: solve.Settings, step_s: float = 0.01) -> str | None:
    """A warning when the walk says the camera clock is off: the calibrated cost at the given offset and
    +-``step_s`` around it (truncated Gauss-Newton on at most :data:`HINT_PAIRS` pairs), a parabola through
    the three, and its minimum if it lies more than 5 ms and 3 std away. An ignored lag of 20 ms makes a
    calibration worse than nominal while its residuals still look like noise; this is what catches it."""
    base = prep.options.clock_offset_s
    t = prep.joints.time_s
    pt = prep.walking.pairs
    rows = np.flatnonzero((pt.t_a_s + base - step_s >= t[0]) & (pt.t_b_s + base + step_s <= t[-1]))
    if rows.size < MIN_PAIRS:
        return None
    rows = rows[np.linspace(0, rows.size - 1, min(rows.size, HINT_PAIRS)).astype(int)]
    fit = replace(settings, solver="gn", bounds=None, adaptive_noise=False, prior=None, loss="l2",
                  max_std=settings.max_std if settings.max_std is not None else DEFAULT_MAX_STD)
    try:
        res = {d: solve.fit(prep.model, resynchronised(prep, base + d, rows), fit) for d in (-step_s, 0.0, step_s)}
    except PoecalError:
        return None
    c_minus, c0, c_plus = (res[d].cost_final for d in (-step_s, 0.0, step_s))
    curvature = (c_plus + c_minus - 2 * c0) / step_s**2
    if not curvature > 0:
        return None
    d_best = -(c_plus - c_minus) / (2 * step_s * curvature)
    dof = max(6 * rows.size - res[0.0].identifiability.rank - 1, 1)
    std = float(np.sqrt(2 * c0 / dof)) / float(np.sqrt(curvature))
    if abs(d_best) <= max(0.005, 3 * std):
        return None
    return (f"the walk fits better with a camera clock lag of about {(base + d_best) * 1e3:+.0f} ms (+- "
            f"{std * 1e3:.1f} ms) than with the {base * 1e3:+.0f} ms given: an ignored lag bends the calibration; give "
            f"{option('clock_offset_s', 'auto')} to estimate it")
