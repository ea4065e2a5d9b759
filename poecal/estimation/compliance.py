"""Compliant joints of a walking robot: a harmonic drive or a series-elastic transmission lets each joint of the
support chain deflect under the torque its actuator holds, so the link's angle is the encoder's less ``c_j
tau_j`` (``c_j = 1 / k_j`` the joint's compliance, rad per N m).

``tau_j`` is what the actuator holds while the robot stands on the support sole
(:func:`poecal.geometry.inertia.support_torques`): from the measured foot wrench when one is given (it carries the
walk's dynamics), else quasi-static from the URDF's inertials (the floor holding the robot's weight). The
compliances are extra parameters of the fit (:class:`poecal.estimation.problem.Observations`), their prior's scale
chosen by the data like the links'. ``auto`` keeps a joint's compliance only where cross-validation over whole
single-support phases says it predicts held-out pairs better (:func:`choose`), and only looks when the rigid
fit leaves residuals above the noise.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..errors import InputError, PoecalWarning, option
from ..geometry import inertia
from ..walking.data import WrenchLog
from . import evaluate, solve
from .pipeline import Prepared
from .problem import Observations, Problem

__all__ = ["TRIGGER_SCALE", "MIN_TORQUE_NM", "MIN_SIGNIFICANCE", "MIN_GAIN", "FOLDS", "Compliance",
           "phase_folds", "pair_torques", "torques", "candidates", "observations", "corrected", "on_link_angles", "held_out_error", "choose",
           "link_result", "check_wrenches"]

#: auto looks for compliance only when the rigid fit leaves residuals this many times the noise.
TRIGGER_SCALE = 1.5
#: A joint whose held torque varies less than this (N m, std over the walk) cannot show a compliance.
MIN_TORQUE_NM = 0.1
#: ... nor one whose compliance, fitted with all the others, is below this many of its std (or negative).
MIN_SIGNIFICANCE = 3.0
#: A compliance is kept when it lowers the cross-validated error by at least this share.
MIN_GAIN = 0.01
FOLDS = 5


@dataclass(frozen=True)
class Compliance:
    """The compliances fitted (rad per N m) with their std, the torques' source and the cross-validation."""

    mode: str  # off | on | auto
    source: str  # wrench (measured) | inertial (quasi-static from the URDF)
    joints: tuple[str, ...]
    values: tuple[float, ...]
    std: tuple[float, ...]
    scores: dict | None = None  # auto: cross-validated held-out mean position error (mm) per tried set
    note: str | None = None  # why nothing was kept, or was not looked for

    def stiffness(self) -> dict[str, float]:
        """Per joint ``1 / c`` (N m per rad; inf for a compliance of 0 or less)."""
        return {j: (1.0 / c if c > 0 else float("inf")) for j, c in zip(self.joints, self.values)}

    def to_json(self) -> dict:
        """The summary's ``compliance`` (the keys a tracker calibration's has, and the std and stiffnesses)."""
        k = self.stiffness()
        return {"mode": self.mode, "source": self.source, "joints": list(self.joints),
                "values_rad_per_Nm": dict(zip(self.joints, self.values)),
                "std_rad_per_Nm": dict(zip(self.joints, self.std)),
                "stiffness_nm_per_rad": k,
                "stiffness_std_nm_per_rad": {j: (s / c ** 2 if c > 0 else float("nan"))
                                             for j, c, s in zip(self.joints, self.values, self.std)},
                "cross_validated_mm": self.scores, "note": self.note}


def _sole(prep: Prepared, foot: str) -> str:
    spec = prep.robot.spec
    return spec.left_foot if foot == "left" else spec.right_foot


def pair_torques(prep: Prepared, table, foot: str, wrenches: WrenchLog | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(tau_a, tau_b), each (N, n): the torque each joint of ``foot``'s chain holds at either frame of the pairs of
    ``table`` (all of that foot's), the robot standing on ``foot``'s sole; the joints' values from the pairs
    (frozen ones at theirs), the wrench at the joint clock's times of the frames."""
    chain = prep.model.chains[foot]
    desc = prep.robot.description
    if not desc.inertials:
        raise InputError(f"{prep.robot.spec.urdf}: the URDF has no <inertial> masses; joint compliance needs them "
                         f"(give {option('compliance', 'off')})")
    offset = prep.options.clock_offset_s
    out = []
    for q, t in ((table.q_a, table.t_a_s), (table.q_b, table.t_b_s)):
        values = dict(prep.robot.spec.freeze or {})
        values.update({j: q[:, k] for k, j in enumerate(table.joint_names)})
        w = wrenches.at(foot, t + offset) if wrenches is not None else None
        out.append(inertia.support_torques(desc, chain.joint_names, values, _sole(prep, foot), len(table), w))
    return out[0], out[1]


def torques(prep: Prepared, wrenches: WrenchLog | None = None) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Per foot, :func:`pair_torques` of all its pairs in ``prep``'s table, in the table's order of that foot."""
    t = prep.walking.pairs
    return {foot: pair_torques(prep, t.of_foot(foot), foot, wrenches) for foot in prep.model.chains}


def candidates(prep: Prepared, tau: dict) -> tuple[str, ...]:
    """The chains' moving joints whose held torque varies by at least :data:`MIN_TORQUE_NM` over the walk (in
    chain order, left's first)."""
    out: dict[str, float] = {}
    for foot, chain in prep.model.chains.items():
        ta, tb = tau[foot]
        if ta.shape[0] == 0:
            continue
        spread = np.r_[ta, tb].std(axis=0)
        for j, s in zip(chain.joint_names, spread):
            out[j] = max(out.get(j, 0.0), float(s))
    return tuple(j for j, s in out.items() if s >= MIN_TORQUE_NM)


def _by_rows(prep: Prepared, tau: dict, rows: np.ndarray) -> dict:
    """The torques of the table's pairs at boolean ``rows``, per foot (as :meth:`Observations.from_walking`)."""
    t = prep.walking.pairs
    out = {}
    for foot in tau:
        m = rows[t.foot == foot]
        out[foot] = (tau[foot][0][m], tau[foot][1][m])
    return out


def observations(prep: Prepared, compliant: tuple[str, ...], tau: dict, rows: np.ndarray | None = None
                 ) -> Observations:
    """The solver's observations of ``prep``'s pairs (at boolean ``rows``, default all) with ``compliant``
    joints."""
    t = prep.walking.pairs
    if rows is None:
        obs = prep.observations
        rows = np.ones(len(t), bool)
    else:
        obs = Observations.from_walking(replace(prep.walking, pairs=t.select(rows)), prep.model)
    if not compliant:
        return obs
    return obs.with_compliance(compliant, _by_rows(prep, tau, rows))


def corrected(prep: Prepared, table, foot: str, values: dict[str, float], tau_ab) -> tuple[np.ndarray, np.ndarray]:
    """(q_a, q_b) of ``foot``'s chain for ``table``'s pairs: the encoders' less each compliant joint's
    deflection ``c tau``."""
    chain = prep.model.chains[foot]
    qa, qb, _ = table.arrays(chain.joint_names)
    c = np.array([values.get(j, 0.0) for j in chain.joint_names])
    return qa - tau_ab[0] * c, qb - tau_ab[1] * c


def on_link_angles(prep: Prepared, values: dict[str, float], tau: dict) -> Prepared:
    """``prep`` with its pairs' joint values the links' (:func:`corrected`): what every check and table after
    the fit should see."""
    t = prep.walking.pairs
    qa, qb = t.q_a.copy(), t.q_b.copy()
    for foot, chain in prep.model.chains.items():
        m = t.foot == foot
        cols = [t.joint_names.index(j) for j in chain.joint_names]
        a, b = corrected(prep, t.select(m), foot, values, tau[foot])
        qa[np.ix_(m, cols)], qb[np.ix_(m, cols)] = a, b
    walking = replace(prep.walking, pairs=t.with_joint_values(qa, qb))
    return replace(prep, walking=walking, observations=Observations.from_walking(walking, prep.model))


def _split(result: solve.Result, prep: Prepared, compliant: tuple[str, ...]) -> tuple[np.ndarray, dict]:
    P = prep.model.n_params
    return result.params[:P], dict(zip(compliant, map(float, result.params[P:])))


def phase_folds(table, folds: int = FOLDS) -> list[np.ndarray]:
    """Boolean masks of ``table``'s pairs, one per fold of whole single-support phases (every ``folds``-th phase),
    the folds that would hold none or all of them left out."""
    phases = np.unique(table.phase)
    masks = [np.isin(table.phase, phases[k::folds]) for k in range(folds)]
    return [m for m in masks if m.any() and not m.all()]


def held_out_error(prep: Prepared, settings: solve.Settings, compliant: tuple[str, ...], tau: dict,
                   folds: int = FOLDS) -> float:
    """Mean position error (mm) of held-out pairs over ``folds`` folds of whole single-support phases (every
    ``folds``-th phase), each predicted by the fit on the other folds with ``compliant`` joints."""
    t = prep.walking.pairs
    phases = np.unique(t.phase)
    errors = []
    for test in phase_folds(t, folds):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PoecalWarning)
            res = solve.fit(prep.model, observations(prep, compliant, tau, ~test), settings)
        params, c = _split(res, prep, compliant)
        for foot, chain in prep.model.chains.items():
            m = test & (t.foot == foot)
            sel = t.select(m)
            if not len(sel):
                continue
            ta, tb = tau[foot]
            own = m[t.foot == foot]
            qa, qb = corrected(prep, sel, foot, c, (ta[own], tb[own]))
            moved = sel.frame_a != sel.frame_b
            errors.append(evaluate.pair_errors(chain, qa[moved], qb[moved], sel.dg[moved], params)[0])
    if not errors:
        raise InputError(f"{len(phases)} single-support phase(s) are too few for {folds}-fold cross-validation of "
                         f"the compliance; walk longer or give {option('compliance', 'on')}")
    return float(np.concatenate(errors).mean())


def choose(prep: Prepared, settings: solve.Settings, tau: dict, say: Callable[[str], None] = lambda _m: None
           ) -> tuple[tuple[str, ...], dict, str | None]:
    """The joints whose compliance lowers the cross-validated held-out error (:func:`held_out_error`), the
    errors tried (``{"rigid": mm, "all": mm, "-joint": mm, ...}``) and why none was kept (None if some were).

    The candidates are the loaded joints whose compliance, fitted all together, is positive and at least
    :data:`MIN_SIGNIFICANCE` of its std; they are kept together if that lowers the error by :data:`MIN_GAIN`,
    then each is dropped again (least significant first) unless dropping it raises the error by that much.
    Together first, because the compliances of one leg's joints explain each other's share: alone, one may
    predict worse than none."""
    loaded = candidates(prep, tau)
    if not loaded:
        return (), {}, f"no joint holds a torque that varies by {MIN_TORQUE_NM} N m or more"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PoecalWarning)
        every = solve.fit(prep.model, observations(prep, loaded, tau), settings)
    _, c = _split(every, prep, loaded)
    std = every.std[prep.model.n_params:]
    z = {j: c[j] / s if np.isfinite(s) and s > 0 else 0.0 for j, s in zip(loaded, std)}
    significant = tuple(sorted((j for j in loaded if z[j] >= MIN_SIGNIFICANCE), key=lambda j: -z[j]))
    if not significant:
        return (), {}, (f"no joint's compliance is positive and {MIN_SIGNIFICANCE:g}x its std or more (of "
                        f"{len(loaded)} loaded)")
    say(f"compliance: {len(significant)} of {len(loaded)} loaded joints significant ({', '.join(significant)}); "
        f"cross-validating over {FOLDS} folds of whole phases")
    rigid = held_out_error(prep, settings, (), tau)
    best = held_out_error(prep, settings, significant, tau)
    scores = {"rigid": rigid, "all": best}
    say(f"held out: rigid {rigid:.4f} mm, with those compliances {best:.4f} mm")
    if not best < rigid * (1 - MIN_GAIN):
        return (), scores, (f"the significant compliances predict held-out phases no better than rigid joints "
                            f"({best:.4g} vs {rigid:.4g} mm)")
    kept = significant
    for j in reversed(significant):
        if len(kept) == 1:
            break
        trial = tuple(x for x in kept if x != j)
        e = held_out_error(prep, settings, trial, tau)
        scores["-" + j] = e
        if e < best * (1 + MIN_GAIN):
            kept, best = trial, min(best, e)
        say(f"without {j}'s compliance: {e:.4f} mm held out ({'dropped' if j not in kept else 'kept'})")
    return kept, scores, None


def link_result(result: solve.Result, prob: Problem) -> solve.Result:
    """The result restricted to the links' parameters (the URDF's), the compliances' information eliminated."""
    P = prob.model.n_params
    if len(result.params) == P:
        return result
    A = replace(prob, prior_w=None).linearise(result.params, prob.workspace()).A
    return solve.restrict(result, A, np.arange(len(result.params)) < P, prob.model.param_names)


def check_wrenches(prep: Prepared, wrenches: WrenchLog) -> None:
    """A one-line error when the wrenches cannot be the floor's on this walk's soles in the soles' frames (N): their
    stamps do not cover the walk's pairs (another log, another time unit), or in a foot's stances its sole's normal
    force does not carry the robot's weight (the URDF's masses) within a factor of 2 (the feet swapped, the force
    down, another unit or frame)."""
    if not prep.robot.description.inertials:
        raise InputError(f"{prep.robot.spec.urdf}: the URDF has no <inertial> masses, which the compliance needs "
                         f"beside {option('wrenches')}; drop it, or use a URDF with masses")
    t = prep.walking.pairs
    offset = prep.options.clock_offset_s
    times = np.r_[t.t_a_s, t.t_b_s] + offset
    w_t = wrenches.time_s
    slack = 2 * float(np.median(np.diff(w_t))) if w_t.size > 1 else 0.0
    if w_t.size < 2 or times.min() < w_t[0] - slack or times.max() > w_t[-1] + slack:
        raise InputError(f"{wrenches.path}: its stamps span {w_t[0]:.3f} to {w_t[-1]:.3f} s, the walk's pairs "
                         f"{times.min():.3f} to {times.max():.3f} s (the joint log's clock): give this walk's "
                         f"wrenches, on the joint log's clock and in its {option('time_unit')}")
    weight = inertia.total_mass(prep.robot.description) * inertia.GRAVITY_M_S2
    for foot, other in (("left", "right"), ("right", "left")):
        sel = t.of_foot(foot)
        if not len(sel):
            continue
        at = sel.t_b_s + offset
        own = float(np.median(wrenches.at(foot, at)[:, 2]))
        theirs = float(np.median(wrenches.at(other, at)[:, 2]))
        if 0.5 * weight <= own <= 2 * weight:
            continue
        why = (f"the {other} foot's columns carry it ({theirs:.3g} N): the feet's columns are swapped"
               if 0.5 * weight <= theirs <= 2 * weight else
               "give the floor's wrench on each sole in the sole's frame (z up, N)")
        raise InputError(f"{wrenches.path}: in the {foot} foot's stances its sole's normal force is {own:.3g} N "
                         f"(median), the robot weighs {weight:.3g} N (the URDF's masses); {why}")
