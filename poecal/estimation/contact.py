"""A support sole that moves with its load (contact compliance): a rubber sole, a soft pad or a soft floor lets
the sole turn and sink under the wrench it carries, so that the paper's fixed sole (eq. 1) holds only up to a
motion that follows the load.

Between the two frames of a pair the sole moves by the twist ``delta = K (w_b - w_a)`` in its own frame, ``w``
the floor's measured wrench on it (force, then torque; made unitless by the robot's weight and that times
:data:`TORQUE_LEVER_M`), one free 6 x 6 ``K`` per foot: a free matrix, so that the sensor's frame and sign
convention need not be known. The predicted motion of a pair is then ``g_a^-1 exp(delta) g_b``. Measured on a walking TALOS under MuJoCo (``--noise none``, 38 stances, through the
actual chain): the sole turned by 17 mrad rms within a stance; linear in the wrench's change it is explained to
1.5 mrad held out over whole phases (99 % of its square). On the real iCub walk it is the best model of the sole
tried (5.8x the noise the data show against 8.8x for the fixed sole, ``studies/icub_misfit.py``).

``auto`` keeps the model only where cross-validation over whole single-support phases says it predicts held-out
pairs better than a fixed sole (:func:`held_out_error`), and looks only when the rigid fit leaves residuals
above the noise.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, replace
from typing import Callable

import numpy as np

from ..errors import InputError, PoecalWarning, option
from ..options import CONTACT
from ..geometry import inertia, lie
from ..walking.data import WrenchLog
from . import compliance as compliance_mod
from . import evaluate, solve
from .pipeline import Prepared
from .problem import CONTACT_INPUTS, CONTACT_OUTPUTS, Observations, Problem

__all__ = ["TORQUE_LEVER_M", "MIN_GAIN", "FOLDS", "Contact", "scale", "regressors", "observations",
           "predicted", "held_out_error", "on_moving_soles", "fit", "in_misfit"]

#: A torque is made unitless by the robot's weight times this lever (a sole's half length).
TORQUE_LEVER_M = 0.1
#: The model is kept when it lowers the cross-validated error by at least this share.
MIN_GAIN = 0.01
FOLDS = compliance_mod.FOLDS


@dataclass(frozen=True)
class Contact:
    """What the moving-sole model found: per foot its K in physical units (rad or m per N and per N m; rows
    :data:`~poecal.estimation.problem.CONTACT_OUTPUTS`, columns
    :data:`~poecal.estimation.problem.CONTACT_INPUTS`) with its std, the cross-validated errors and, where it was
    not kept, why."""

    mode: str
    kept: bool
    matrices: dict | None = None  # foot -> (6, 6)
    std: dict | None = None
    scores: dict | None = None  # held-out mean position error (mm): fixed, moving
    note: str | None = None

    def to_json(self) -> dict:
        out = {"mode": self.mode, "kept": self.kept, "outputs": list(CONTACT_OUTPUTS),
               "inputs": list(CONTACT_INPUTS), "cross_validated_mm": self.scores, "note": self.note}
        if self.matrices is not None:
            out["matrix"] = {f: np.asarray(m).tolist() for f, m in self.matrices.items()}
            out["std"] = {f: np.asarray(m).tolist() for f, m in self.std.items()}
        return out


def scale(prep: Prepared) -> np.ndarray:
    """(6,) what each wrench component is divided by (N, N m): the robot's weight, and that times
    :data:`TORQUE_LEVER_M`."""
    weight = inertia.total_mass(prep.robot.description) * inertia.GRAVITY_M_S2
    return np.r_[np.full(3, weight), np.full(3, weight * TORQUE_LEVER_M)]


def regressors(prep: Prepared, table, foot: str, wrenches: WrenchLog) -> tuple[np.ndarray, np.ndarray]:
    """(dw (N, 6), M (N, 6, 6)) of ``table``'s pairs on ``foot``: the change of its measured wrench between the
    frames (at the joint clock's times of the frames), unitless (:func:`scale`), and ``Ad(g_b^-1)`` through the
    nominal chain, the map of the sole's twist to the camera's at frame b (see
    :class:`~poecal.estimation.problem.Observations`)."""
    offset, s = prep.options.clock_offset_s, scale(prep)
    dw = (wrenches.at(foot, table.t_b_s + offset) - wrenches.at(foot, table.t_a_s + offset)) / s
    chain = prep.model.chains[foot]
    g_b = chain.fk(table.arrays(chain.joint_names)[1]).reshape(-1, 4, 4)
    return dw, np.asarray(lie.adjoint(np.linalg.inv(g_b))).reshape(-1, 6, 6)


def observations(prep: Prepared, wrenches: WrenchLog, rows: np.ndarray | None = None) -> Observations:
    """The solver's observations of ``prep``'s pairs (at boolean ``rows``, default all) on moving soles."""
    t = prep.walking.pairs
    if rows is None:
        obs, sel = prep.observations, t
    else:
        sel = t.select(rows)
        obs = Observations.from_walking(replace(prep.walking, pairs=sel), prep.model)
    return obs.with_contact({foot: regressors(prep, sel.of_foot(foot), foot, wrenches) for foot in prep.model.chains
                             if len(sel.of_foot(foot))})


def predicted(chain, q_a, q_b, params, K, dw, M) -> np.ndarray:
    """(N, 4, 4) the motions ``g_a^-1 exp(K dw) g_b = dg_n exp(M K dw)`` of a chain at link ``params`` on a sole
    moving by ``K`` (6 x 6; :func:`regressors`)."""
    u = np.einsum("nij,nj->ni", np.asarray(M), np.asarray(dw) @ np.asarray(K).T)
    return chain.relative_pose(q_a, q_b, params).reshape(-1, 4, 4) @ np.asarray(lie.exp(u)).reshape(-1, 4, 4)


def held_out_error(prep: Prepared, settings: solve.Settings, wrenches: WrenchLog, moving: bool,
                   folds: int = FOLDS) -> float:
    """Mean position error (mm) of held-out pairs over ``folds`` folds of whole single-support phases, each
    predicted by the fit on the other folds, on moving soles or (``moving`` False) fixed ones."""
    t = prep.walking.pairs
    phases = np.unique(t.phase)
    errors = []
    for test in compliance_mod.phase_folds(t, folds):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", PoecalWarning)
            obs = observations(prep, wrenches, ~test) if moving else \
                Observations.from_walking(replace(prep.walking, pairs=t.select(~test)), prep.model)
            res = solve.fit(prep.model, obs, settings)
        prob = Problem.build(prep.model, obs, settings.sigma_rot_rad, settings.sigma_trans_m, None, False)
        P = prep.model.n_params
        for foot, chain in prep.model.chains.items():
            sel = t.select(test & (t.foot == foot))
            if not len(sel):
                continue
            qa, qb, dg = sel.arrays(chain.joint_names)
            K = prob.contact_matrix(foot, res.params) if moving else None
            if K is None:
                dg_n = chain.relative_pose(qa, qb, res.params[:P])
            else:
                dg_n = predicted(chain, qa, qb, res.params[:P], K, *regressors(prep, sel, foot, wrenches))
            errors.append(evaluate.pose_errors(dg, dg_n)[0])
    if not errors:
        raise InputError(f"{len(phases)} single-support phase(s) are too few for {folds}-fold cross-validation of "
                         f"the sole's motion; walk longer or give {option('contact', 'on')}")
    return float(np.concatenate(errors).mean())


def on_moving_soles(prep: Prepared, prob: Problem, params: np.ndarray) -> Prepared:
    """``prep`` with each pair's measured motion less its sole's motion at ``params`` (``dg exp(-Ad(g_b^-1)
    delta)``: what a fixed sole would have given), what every check and table after the fit should see."""
    t = prep.walking.pairs
    dg = t.dg.copy()
    for foot in prob.obs.contact_chains:
        m = t.foot == foot
        dg[m] = prob.measured_motions(foot, params)
    walking = replace(prep.walking, pairs=replace(t, dg=dg))
    return replace(prep, walking=walking, observations=Observations.from_walking(walking, prep.model))


def fit(prep: Prepared, result: solve.Result, settings: solve.Settings, mode: str, wrenches: WrenchLog | None,
        trigger_scale: float = compliance_mod.TRIGGER_SCALE, say: Callable[[str], None] = lambda _m: None
        ) -> tuple[Prepared, solve.Result, Contact | None, solve.Result | None]:
    """The moving-sole model after the rigid fit ``result``: ``on`` fits it, ``auto`` only when ``result``'s
    residuals are above ``trigger_scale`` times the noise and keeps it only if it predicts held-out phases
    :data:`MIN_GAIN` better, ``off`` leaves it. Returns the pairs as a fixed sole would have given them, the links'
    result, the :class:`Contact` (None: off) and the rigid result it replaced (None if it did not)."""
    if mode not in CONTACT:
        raise InputError(f"{option('contact')} {mode!r}: use {', '.join(CONTACT)}")
    if mode == "off":
        return prep, result, None, None
    if wrenches is None:
        if mode == "on":
            raise InputError(f"{option('contact', 'on')} needs the soles' measured wrenches: give "
                             f"{option('wrenches')} FILE")
        return prep, result, Contact(mode, False, note=f"no {option('wrenches')} given"), None
    if mode == "auto" and prep.options.strategy == "anchored":
        return prep, result, Contact(mode, False, note="anchored pairs: the model is of relative pairs"), None
    if mode == "auto" and result.sigma_scale <= trigger_scale:
        return prep, result, Contact(mode, False, note=(f"the rigid fit's residuals are {result.sigma_scale:.3g}x "
                                                        f"the noise: a fixed sole explains the walk")), None
    scores = None
    if mode == "auto":
        say(f"moving soles: cross-validating over {FOLDS} folds of whole phases")
        fixed = held_out_error(prep, settings, wrenches, moving=False)
        moving = held_out_error(prep, settings, wrenches, moving=True)
        scores = {"fixed": fixed, "moving": moving}
        say(f"held out: fixed soles {fixed:.4f} mm, moving with their wrench {moving:.4f} mm")
        if not moving < fixed * (1 - MIN_GAIN):
            return prep, result, Contact(mode, False, scores=scores, note=(
                f"soles moving with their wrench predict held-out phases no better than fixed ones ({moving:.4g} vs "
                f"{fixed:.4g} mm)")), None
    obs = observations(prep, wrenches)
    full = solve.fit(prep.model, obs, settings, progress=say)
    prob = Problem.build(prep.model, obs, settings.sigma_rot_rad, settings.sigma_trans_m, None, settings.compiled)
    s = scale(prep)
    matrices = {f: prob.contact_matrix(f, full.params) / s[None, :] for f in prob.obs.contact_chains}
    std = {f: prob.contact_matrix(f, full.std) / s[None, :] for f in prob.obs.contact_chains}
    moved = {}
    for f in matrices:  # the sole's motion between the frames of a pair, 95th percentile
        delta = obs.contact[f][0] @ prob.contact_matrix(f, full.params).T
        moved[f] = (np.percentile(np.linalg.norm(delta[:, :3], axis=1), 95) * 1e3,
                    np.percentile(np.linalg.norm(delta[:, 3:], axis=1), 95) * 1e3)
    say("moving soles: kept; a pair's sole moves by up to " + ", ".join(
        f"{r:.2g} mrad and {v:.2g} mm ({f})" for f, (r, v) in moved.items()) + " (95th percentile)")
    links = compliance_mod.link_result(full, prob)
    return on_moving_soles(prep, prob, full.params), links, Contact(mode, True, matrices, std, scores), result


def in_misfit(misfit: str, result: solve.Result, fixed: solve.Result) -> str:
    """A misfit's text when the moving soles were kept: they explained the residuals, not a bent leg."""
    return misfit.replace("; likely causes: ", (
        f" (with the soles moving with their wrenches, kept by cross-validation, the residuals are "
        f"{result.sigma_scale:.3g}x the noise against {fixed.sigma_scale:.3g}x on fixed soles: the walk does not "
        "tell that motion from the legs' kinematics); likely causes: "), 1)
