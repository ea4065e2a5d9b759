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

__all__ = ["DEFAULT_SEARCH_S", "ClockOffset", "resynchronised", "estimate_clock_offset", "HINT_PAIRS", "HINT_REACH_S", "parabola_vertex", "lag_hint"]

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
HINT_PAIRS = 600

#: How far the lag check follows a cost that keeps falling away from the given lag [s].
HINT_REACH_S = 0.16


def parabola_vertex(x: np.ndarray, c: np.ndarray) -> tuple[float, float]:
    """``(x_min, c'')``: the vertex and the second derivative of the parabola through three points.

    >>> parabola_vertex(np.array([-1.0, 0.5, 2.0]), np.array([9.0, 2.25, 0.0]))  # (x - 2)^2
    (2.0, 2.0)
    """
    x1, x2, x3 = (float(v) for v in x)
    c1, c2, c3 = (float(v) for v in c)
    a = ((c3 - c2) / (x3 - x2) - (c2 - c1) / (x2 - x1)) / (x3 - x1)
    b = (c2 - c1) / (x2 - x1) - a * (x1 + x2)
    return (-b / (2 * a) if a != 0 else float("nan")), 2 * a


def lag_hint(prep: Prepared, settings: solve.Settings, step_s: float = 0.01, reach_s: float = HINT_REACH_S
             ) -> str | None:
    """A warning when the walk says the camera clock is off: the calibrated cost at the given offset and
    +-``step_s`` around it (on at most :data:`HINT_PAIRS` pairs: a truncated Gauss-Newton fit at the given
    offset, and at each offset the cost one Gauss-Newton step from it reaches,
    :func:`~poecal.estimation.solve.one_step_cost`), a parabola through the three, and its minimum if it lies
    more than 5 ms and 3 std away. Where the cost still falls beyond a
    step, the check follows it outward (2, 4, 8 ... steps, up to ``reach_s``) until it rises and fits the
    parabola there; a cost falling all the way is named too. An ignored lag of 20 ms makes a calibration worse
    than nominal while its residuals still look like noise; this is what catches it."""
    base = prep.options.clock_offset_s
    t = prep.joints.time_s
    pt = prep.walking.pairs

    def within(margin):
        return np.flatnonzero((pt.t_a_s + base - margin >= t[0]) & (pt.t_b_s + base + margin <= t[-1]))

    rows = within(reach_s)  # the same pairs at every lag tried, so that their costs compare
    if rows.size < MIN_PAIRS:
        rows, reach_s = within(step_s), step_s
    if rows.size < MIN_PAIRS:
        return None
    rows = rows[np.linspace(0, rows.size - 1, min(rows.size, HINT_PAIRS)).astype(int)]
    fit = replace(settings, solver="gn", bounds=None, adaptive_noise=False, prior=None, loss="l2",
                  max_std=settings.max_std if settings.max_std is not None else DEFAULT_MAX_STD)
    ranks = {}

    def cost(d: float) -> float:
        c, ranks[d] = solve.one_step_cost(prep.model, resynchronised(prep, base + d, rows), fit, at)
        return c

    try:
        # from the truncated fit, not the calibration's own estimate: that one has taken up some of the lag in
        # its weakly determined directions, and one step from it misplaces a 30 ms lag by 6 ms
        at = solve.fit(prep.model, resynchronised(prep, base, rows), fit).params
        xs = [-step_s, 0.0, step_s]
        cs = [cost(d) for d in xs]
        d_best, curvature = parabola_vertex(np.array(xs), np.array(cs))
        if not (curvature > 0 and abs(d_best) <= step_s):  # falling beyond a step: follow it until it rises
            side = -1.0 if cs[0] < cs[2] else 1.0
            pts = [(-side * step_s, cs[1 - int(side)]), (0.0, cs[1]), (side * step_s, cs[1 + int(side)])]
            d = 2 * step_s
            while pts[-1][1] < pts[-2][1] and d <= reach_s + 1e-12:
                pts.append((side * d, cost(side * d)))
                d *= 2
            if pts[-1][1] < pts[-2][1]:
                return (f"the walk fits better the further the camera clock lag goes, up to "
                        f"{(base + pts[-1][0]) * 1e3:+.0f} ms tried (the cost still falling there), than with the "
                        f"{base * 1e3:+.0f} ms given: an ignored lag bends the calibration; check the clocks and give "
                        f"{option('clock_offset_s', 'auto')} with a search that reaches further")
            # one step from the given lag's fit misplaces a far minimum by several ms: the bracket's three by fits
            xs = [x for x, _ in pts[-3:]]
            cs = [solve.fit(prep.model, resynchronised(prep, base + x, rows), fit).cost_final for x in xs]
    except PoecalError:
        return None
    d_best, curvature = parabola_vertex(np.array(xs), np.array(cs))
    if not curvature > 0:
        return None
    c0 = min(cs)
    dof = max(6 * rows.size - ranks[0.0] - 1, 1)
    std = float(np.sqrt(2 * c0 / dof)) / float(np.sqrt(curvature))
    if abs(d_best) <= max(0.005, 3 * std):
        return None
    return (f"the walk fits better with a camera clock lag of about {(base + d_best) * 1e3:+.0f} ms (+- "
            f"{std * 1e3:.1f} ms) than with the {base * 1e3:+.0f} ms given: an ignored lag bends the calibration; give "
            f"{option('clock_offset_s', 'auto')} to estimate it")
