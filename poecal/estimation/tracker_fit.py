"""Tracker calibration: a fixed-base chain (an arm; on a humanoid, camera -> hand) calibrated
from postures measured by a tracker, with the tracker frame and the marker body fitted along; and the
cross-validation that says how well it predicts postures it has not seen.

The result folder is a calibration result like ``poecal calibrate``'s (calibrated and nominal URDF, the
parameter, direction, history and spectrum tables, summary, report), plus ``measurements.parquet`` (per
posture: the residual before and after, its held-out error in cross-validation, the robust weight) and
``frames_fitted.parquet`` (the tracker frame and marker body fitted with the calibrated chain, and with the
nominal chain: the baseline that ``poecal validate`` compares with).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable, Mapping

import numpy as np

from .. import options as options_mod
from ..errors import InputError, MisfitError, PoecalWarning, SolveError, option
from ..geometry import inertia, lie, urdf
from ..geometry.chain import Model, is_rotation
from ..walking import data
from . import evaluate, identify, solve, tracking
from . import prior as prior_mod

__all__ = ['TrackerCalibration', 'calibrate_tracker', 'COMPLIANCE', 'TRACKER_SETTINGS', 'TrackerInputs', 'Setup', 'load', 'check_size', 'problem', 'fit', 'nominal_frames', 'frames_of', 'compliance_of', 'point_errors', 'rotation_errors', 'ALL_PAIRS_UP_TO', 'PAIR_PARTNERS', 'pair_partners', 'relative_point_errors', 'relative_pose_errors', 'pair_errors', 'Folds', 'fold_fits', 'cross_validate', 'SCREEN_STEPS', 'SCREEN_MARGIN', 'MIN_GAIN', 'screen_compliance', 'ComplianceChoice', 'choose_compliance', 'frames_fit', 'MISFIT_FACTOR', 'GROSS_FACTOR', 'nominal_rms_mm', 'bend_rms_mm', 'diagnose', 'check_nominal', 'loaded_joints', 'chain_result', 'result_information', 'frames_table', 'frames_from_table']


@dataclass(frozen=True, eq=False)
class TrackerCalibration:
    """A tracker calibration: the setup, the fit with its problem, the frames fitted with it and with the nominal
    chain, the cross-validation, the compliances chosen and what the checks found."""

    setup: Setup
    result: solve.Result
    problem: tracking.TrackerProblem
    frames: dict  # the tracker frame and marker body fitted with the calibrated chain
    nominal_frames: dict  # ... and with the nominal chain (the baseline)
    cross_validation: dict
    compliant: tuple[str, ...]
    compliance: dict[str, float]  # rad/Nm per compliant joint
    choice: "ComplianceChoice | None"  # how auto chose the compliances
    misfit: str | None
    train_calibrated_mm: np.ndarray  # per posture and point
    train_nominal_mm: np.ndarray
    predicted: np.ndarray  # the calibrated chain's predictions of the measured postures
    predicted_nominal: np.ndarray

    @property
    def chain_params(self) -> np.ndarray:
        return self.result.params[self.problem.layout.chain]


def calibrate_tracker(inputs: TrackerInputs, settings: solve.Settings, progress: Callable[[str], None] | None = None,
                      accept_misfit: bool = False) -> TrackerCalibration:
    """Load, check, calibrate and cross-validate (:class:`TrackerCalibration`)."""
    say = progress or (lambda _m: None)
    say(f"reading {inputs.urdf.name}, {inputs.measurements.name}")
    setup = load(inputs)
    meas = setup.measurements
    for note in meas.notes:
        say(f"note: {note}")
    check_size(setup, (), inputs.folds)
    misfit = check_nominal(setup, inputs, accept_misfit, settings)
    compliant: tuple[str, ...] = ()
    choice = None
    folds = Folds.make(setup, settings, inputs.folds)
    if inputs.compliance == "on":
        compliant = loaded_joints(setup)
    elif inputs.compliance == "auto":
        say("choosing the joints whose compliance cross-validation keeps (greedy; each round screens every "
            "joint from the folds' fits and cross-validates the best)")
        choice = choose_compliance(setup, settings, inputs.folds, say, folds)
        compliant = choice.joints
    check_size(setup, compliant, inputs.folds)
    what = f"{meas.points.shape[1]} marker points" if meas.points is not None else "a marker body's pose"
    say(f"{meas.count} postures, {what} each; {setup.chain.n_joints} joints"
        + (f", compliance of {', '.join(compliant)}" if compliant else ""))
    result, prob = fit(setup, settings, compliant=compliant, say=say)
    if result.sigma_scale > evaluate.MISFIT_SCALE:
        note = (f"after calibration the residuals are {result.sigma_scale:.3g}x the stated noise: unmodelled effects "
                f"(an arm bending under gravity: try {option('compliance', 'auto')}; backlash) or a noise stated too "
                "low; trust the cross-validated errors, not the training fit")
        misfit = f"{misfit}; {note}" if misfit else note
    if misfit:
        warnings.warn(misfit, PoecalWarning, stacklevel=2)
    base = nominal_frames(setup, settings)
    say(f"{inputs.folds}-fold cross-validation over the postures (each fold calibrated again)")
    cv = choice.cv if choice is not None else cross_validate(setup, settings, compliant, folds=folds)
    chain_params = result.params[prob.layout.chain]
    frames = prob.frames(result.params)
    comp = compliance_of(result, prob)
    pred = tracking.predict(setup.model, chain_params, frames, meas.q, comp, setup.torque)
    pred0 = tracking.predict(setup.model, setup.model.nominal, base, meas.q)
    train_cal, train_nom = point_errors(pred, meas), point_errors(pred0, meas)
    return TrackerCalibration(setup, result, prob, frames, base, cv, compliant, comp, choice, misfit, train_cal,
                              train_nom, pred, pred0)


COMPLIANCE = options_mod.COMPLIANCE
#: How a tracker calibration is solved by default: a motion-capture marker's noise (0.5 mm per coordinate, 1 mrad
#: per rotation component of a body's pose) and the Huber loss, since real postures include a few that disagree
#: with the rest.
TRACKER_SETTINGS = solve.Settings(sigma_rot_rad=1e-3, sigma_trans_m=5e-4, loss="huber")


@dataclass(frozen=True)
class TrackerInputs:
    urdf: Path
    base: str
    tool: str
    measurements: Path
    freeze: Mapping[str, float] = field(default_factory=dict)
    compliance: str = "off"  # off | on (every joint) | auto (the joints cross-validation keeps)
    gravity: tuple[float, float, float] = (0.0, 0.0, -1.0)  # in the base frame
    folds: int = 5

    def __post_init__(self):
        if self.compliance not in COMPLIANCE:
            raise InputError(f"unknown {option('compliance')} {self.compliance!r}; use one of {', '.join(COMPLIANCE)}")
        if self.folds < 2:
            raise InputError(f"{option('folds')} is {self.folds}; cross-validation needs at least 2 folds")


@dataclass(frozen=True, eq=False)
class Setup:
    description: urdf.Description
    model: Model  # chain "arm": base -> tool
    measurements: data.Measurements
    torque: np.ndarray | None  # gravity torques per posture (compliance)

    @property
    def chain(self):
        return self.model.chains["arm"]


def load(inputs: TrackerInputs) -> Setup:
    desc = urdf.load(inputs.urdf)
    model = urdf.build_model(desc, {"arm": (inputs.base, inputs.tool)}, inputs.freeze)
    chain = model.chains["arm"]
    meas = data.read_measurements(inputs.measurements, chain.joint_names, inputs.freeze, model.mimic)
    torque = None
    if inputs.compliance != "off":
        torque = inertia.gravity_torques(desc, chain.joint_names, meas.q, inputs.base, inputs.gravity, inputs.freeze)
    return Setup(desc, model, meas, torque)


def check_size(setup: Setup, compliant=(), folds: int = 5) -> None:
    """One line when the postures cannot determine the unknowns: fewer equations than unknowns (the chain's
    parameters, the tracker frame, the marker, the compliances), or too few postures for the folds."""
    meas = setup.measurements
    layout = tracking.Layout.make(setup.model, "points" if meas.points is not None else "pose",
                                  meas.points.shape[1] if meas.points is not None else 0, compliant)
    unknowns = len(layout.names)
    if meas.equations < unknowns:
        per = meas.equations // meas.count
        raise InputError(f"{meas.path}: {meas.count} postures give {meas.equations} equations for {unknowns} unknowns "
                         f"({setup.model.n_params} joint-origin parameters, {unknowns - setup.model.n_params} of the "
                         f"tracker frame, marker and compliance); record at least {-(-unknowns // per)} postures")
    if meas.count < 2 * folds:
        raise InputError(f"{meas.path}: {meas.count} postures are too few for {folds}-fold cross-validation; record "
                         f"at least {2 * folds}, or give {option('folds', max(2, meas.count // 2))}")


def problem(setup: Setup, settings: solve.Settings, meas: data.Measurements | None = None,
            compliant: tuple[str, ...] = ()) -> tracking.TrackerProblem:
    """The tracker problem of ``meas`` (default: all of the setup's), the frames' starting values fitted."""
    meas = meas if meas is not None else setup.measurements
    torque = None  # carried whenever the setup has it: a problem can then take any compliances
    if setup.torque is not None:
        torque = setup.torque[_rows_of(setup.measurements, meas)]
    return tracking.TrackerProblem.build(setup.model, meas, settings.sigma_trans_m, settings.sigma_rot_rad,
                                         compliant, torque)


def fit(setup: Setup, settings: solve.Settings, meas: data.Measurements | None = None,
        compliant: tuple[str, ...] = (), say=None, prob: tracking.TrackerProblem | None = None
        ) -> tuple[solve.Result, tracking.TrackerProblem]:
    """The calibration of ``meas`` (default: all of the setup's), frames fitted along; ``prob``: the problem of
    the same postures built before (:func:`problem`), given the compliances of ``compliant``."""
    prob = problem(setup, settings, meas, compliant) if prob is None else prob.with_compliant(compliant)
    groups, fixed = _groups(prob)
    return solve.fit_problem(prob, settings, say or (lambda _m: None), groups, fixed), prob


def _rows_of(all_meas: data.Measurements, meas: data.Measurements) -> np.ndarray:
    if meas is all_meas:
        return np.arange(all_meas.count)
    lookup = {int(r): k for k, r in enumerate(all_meas.rows)}
    return np.array([lookup[int(r)] for r in meas.rows])


def _groups(prob: tracking.TrackerProblem) -> tuple[prior_mod.Groups, dict]:
    """The chain's parameters in one tied group (chosen by the data), the frames flat, compliance apart."""
    L = prob.layout
    names = L.names
    base = prior_mod.Groups.make("tied", names[L.chain])
    index = np.zeros(len(names), int)
    factor = np.ones(len(names))
    index[L.chain], factor[L.chain] = base.index, base.factor
    index[L.tracker], index[L.marker] = 1, 1
    group_names = ["metre_equivalent", "frames"]
    if L.compliance.stop > L.compliance.start:
        index[L.compliance] = 2
        group_names.append("compliance")
    groups = prior_mod.Groups(index, tuple(group_names), factor)
    return groups, {1: tracking.FLAT_STD}


def frames_fit(model: Model, meas: data.Measurements, settings: solve.Settings,
               prob: tracking.TrackerProblem | None = None) -> dict:
    """The tracker frame and marker body that fit ``meas`` best with the chain held at ``model``'s nominal: least
    squares under the stated noise (points, or poses' positions and rotations), from the closed-form start."""
    fixed = replace(settings, prior=(1e-12, 1e-12), solver="gn", bounds=None, loss="l2")
    prob = prob if prob is not None else tracking.TrackerProblem.build(model, meas, settings.sigma_trans_m,
                                                                       settings.sigma_rot_rad)
    groups, fixed_groups = _groups(prob)
    return prob.frames(solve.fit_problem(prob, fixed, lambda _m: None, groups, fixed_groups).params)


def nominal_frames(setup: Setup, settings: solve.Settings, meas: data.Measurements | None = None,
                   prob: tracking.TrackerProblem | None = None) -> dict:
    """The baseline: the nominal chain, only the tracker frame and the marker body fitted."""
    meas = meas if meas is not None else setup.measurements
    return frames_fit(setup.model, meas, settings, prob if prob is not None else problem(setup, settings, meas))


def frames_of(setup: Setup, result: solve.Result, prob: tracking.TrackerProblem) -> dict:
    return prob.frames(result.params)


def compliance_of(result: solve.Result, prob: tracking.TrackerProblem) -> dict[str, float]:
    L = prob.layout
    return {n.rsplit(".", 1)[0]: float(v) for n, v in zip(L.names[L.compliance], result.params[L.compliance])}


def point_errors(pred: np.ndarray, meas: data.Measurements) -> np.ndarray:
    """Per posture and point: the distance between predicted and measured marker points (mm); for poses the
    position error (mm)."""
    if meas.points is not None:
        return np.linalg.norm(pred - meas.points, axis=2) * 1e3
    return np.linalg.norm(pred[:, :3, 3] - meas.poses[:, :3, 3], axis=1)[:, None] * 1e3


def rotation_errors(pred: np.ndarray, meas: data.Measurements) -> np.ndarray | None:
    if meas.poses is None:
        return None
    dR = np.transpose(pred[:, :3, :3], (0, 2, 1)) @ meas.poses[:, :3, :3]
    return np.linalg.norm(np.asarray(lie.log_so3(dR)).reshape(-1, 3), axis=1) * 1e3


#: The pair check compares every ordered pair of postures up to this many postures; beyond, each posture is
#: compared with PAIR_PARTNERS others drawn once (seeded): linear in the postures, where all pairs of 100 000
#: postures would be 10^10 (80 GB).
ALL_PAIRS_UP_TO = 400


PAIR_PARTNERS = 200


def pair_partners(n: int, seed: int = 0) -> list[np.ndarray]:
    """Per posture ``a``, the postures ``b != a`` it is compared with: all of them up to
    :data:`ALL_PAIRS_UP_TO` postures, else :data:`PAIR_PARTNERS` drawn without repetition (seeded).

    >>> [b.tolist() for b in pair_partners(3)]
    [[1, 2], [0, 2], [0, 1]]
    >>> {len(b) for b in pair_partners(1000)}, any(a in b for a, b in enumerate(pair_partners(1000)))
    ({200}, False)
    """
    if n <= ALL_PAIRS_UP_TO:
        return [np.delete(np.arange(n), a) for a in range(n)]
    rng = np.random.default_rng(seed)
    out = []
    for a in range(n):
        b = rng.choice(n - 1, PAIR_PARTNERS, replace=False)
        out.append(np.sort(b + (b >= a)))  # skip a itself
    return out


def relative_point_errors(pred: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """The tracker-frame-free check of predicted marker points (N, M, 3) against measured ones: for ordered
    pairs of postures (a, b) (:func:`pair_partners`), b's points in a's marker-body frame, measured against
    predicted (each body frame the rigid fit of a's own points onto a's measured layout), mean over the points
    (mm); one value per pair. With fewer than three points, which fix no body frame, each point's distance
    from a to b, measured against predicted. Either way a rigid error of the predictions' tracker frame
    cancels exactly.

    >>> P = np.random.default_rng(0).normal(size=(4, 3, 3))
    >>> bool(np.allclose(relative_point_errors(P @ np.diag([1.0, -1, -1]) + 2.0, P), 0.0))
    True
    >>> bool(np.allclose(relative_point_errors(P[:, :1] @ np.diag([1.0, -1, -1]) + 2.0, P[:, :1]), 0.0))
    True
    """
    if measured.shape[1] < 3:
        return np.concatenate([np.abs(np.linalg.norm(measured[b] - measured[a], axis=2)
                                      - np.linalg.norm(pred[b] - pred[a], axis=2)).mean(1) * 1e3
                               for a, b in enumerate(pair_partners(measured.shape[0]))] or [np.zeros(0)])
    centred = measured - measured.mean(1, keepdims=True)  # each posture's layout, the body frame's reference
    err = []
    for a, b in enumerate(pair_partners(measured.shape[0])):
        Tm = tracking.kabsch(centred[a], measured[a])  # measured body frame of a (a translation)
        Tp = tracking.kabsch(centred[a], pred[a])  # predicted body frame of a
        seen = (measured[b] - Tm[:3, 3]) @ Tm[:3, :3]  # b's points in a's measured frame
        said = (pred[b] - Tp[:3, 3]) @ Tp[:3, :3]
        err.append(np.linalg.norm(seen - said, axis=2).mean(1) * 1e3)
    return np.concatenate(err) if err else np.zeros(0)


def relative_pose_errors(pred: np.ndarray, measured: np.ndarray) -> np.ndarray:
    """The same for body poses (N, 4, 4): the position error (mm) of b's pose in a's, per pair."""
    meas_inv, pred_inv = np.linalg.inv(measured), np.linalg.inv(pred)
    err = []
    for a, b in enumerate(pair_partners(measured.shape[0])):
        d = (meas_inv[a] @ measured[b])[:, :3, 3] - (pred_inv[a] @ pred[b])[:, :3, 3]
        err.append(np.linalg.norm(d, axis=1) * 1e3)
    return np.concatenate(err) if err else np.zeros(0)


def pair_errors(model: Model, chain_params, frames: dict, meas: data.Measurements, compliance=None, torque=None
                ) -> np.ndarray:
    """The tracker-frame-free check of a chain and its frames on ``meas``: :func:`relative_point_errors` (or
    :func:`relative_pose_errors`) of its predictions."""
    pred = tracking.predict(model, chain_params, frames, meas.q, compliance, torque)
    if meas.points is not None:
        return relative_point_errors(pred, meas.points)
    return relative_pose_errors(pred, meas.poses)


@dataclass(frozen=True)
class Folds:
    """K folds of a setup's postures and what every model cross-validated on them shares: the nominal baseline
    (the nominal chain, its tracker frame and marker fitted on each training fold) and its held-out errors."""

    tests: tuple[np.ndarray, ...]
    trains: tuple[np.ndarray, ...]
    problems: tuple[tracking.TrackerProblem, ...]  # per fold: its training postures' problem (rigid)
    baseline: tuple[dict, ...]  # per fold: the nominal chain's frames
    nominal: dict  # the baseline's held-out errors, keyed like cross_validate's

    @classmethod
    def make(cls, setup: Setup, settings: solve.Settings, k: int = 5, seed: int = 0) -> "Folds":
        meas = setup.measurements
        tests = tracking.Split.make(meas.count, k, seed).folds
        trains = tuple(np.setdiff1d(np.arange(meas.count), test) for test in tests)
        problems = tuple(problem(setup, settings, meas.select(train)) for train in trains)
        base = tuple(nominal_frames(setup, settings, prob=p) for p in problems)
        nom = np.zeros((meas.count, meas.points.shape[1] if meas.points is not None else 1))
        rot = np.zeros(meas.count)
        pairs = []
        for test, frames in zip(tests, base):
            m_test = meas.select(test)
            pred = tracking.predict(setup.model, setup.model.nominal, frames, m_test.q)
            nom[test] = point_errors(pred, m_test)
            if meas.poses is not None:
                rot[test] = rotation_errors(pred, m_test)
            pairs.append(pair_errors(setup.model, setup.model.nominal, frames, m_test))
        out = {"heldout_mm_nominal": nom, "pairs_mm_nominal": np.concatenate(pairs)}
        if meas.poses is not None:
            out["heldout_mrad_nominal"] = rot
        return cls(tests, trains, problems, base, out)


def fold_fits(setup: Setup, settings: solve.Settings, folds: Folds, compliant: tuple[str, ...] = ()
              ) -> list[tuple[solve.Result, tracking.TrackerProblem]]:
    """The calibration of each training fold."""
    return [fit(setup, settings, compliant=compliant, prob=p) for p in folds.problems]


def cross_validate(setup: Setup, settings: solve.Settings, compliant: tuple[str, ...] = (), k: int = 5,
                   seed: int = 0, folds: Folds | None = None, fits=None) -> dict:
    """K-fold over postures: per posture (each held out once) the held-out errors of the calibrated chain and
    of the nominal chain (frames fitted on the same training folds), and the tracker-frame-free pair check on
    the held-out postures of every fold. ``folds`` and ``fits`` (:func:`fold_fits`) reuse what is computed."""
    meas = setup.measurements
    folds = folds or Folds.make(setup, settings, k, seed)
    fits = fits or fold_fits(setup, settings, folds, compliant)
    cal = np.zeros_like(folds.nominal["heldout_mm_nominal"])
    rot_cal = np.zeros(meas.count)
    pairs_cal = []
    for test, (res, prob) in zip(folds.tests, fits):
        m_test = meas.select(test)
        frames, comp = prob.frames(res.params), compliance_of(res, prob)
        torque = setup.torque[test] if setup.torque is not None else None
        pred = tracking.predict(setup.model, res.params[prob.layout.chain], frames, m_test.q, comp, torque)
        cal[test] = point_errors(pred, m_test)
        if meas.poses is not None:
            rot_cal[test] = rotation_errors(pred, m_test)
        pairs_cal.append(pair_errors(setup.model, res.params[prob.layout.chain], frames, m_test, comp, torque))
    out = {"heldout_mm_calibrated": cal, "heldout_mm_nominal": folds.nominal["heldout_mm_nominal"],
           "pairs_mm_calibrated": np.concatenate(pairs_cal), "pairs_mm_nominal": folds.nominal["pairs_mm_nominal"],
           "folds": [f.tolist() for f in folds.tests]}
    if meas.poses is not None:
        out.update(heldout_mrad_calibrated=rot_cal, heldout_mrad_nominal=folds.nominal["heldout_mrad_nominal"])
    return out


#: Gauss-Newton steps of the screening: from a fold's fit without the candidate, each step re-weighting the
#: postures and re-choosing the prior's scales as a full fit does; two reach the held-out error of the fit
#: itself to within 1 % on the shipped TIAGo file (the ranking needs no more).
SCREEN_STEPS = 2
#: The screening's candidates within this factor of the best one are cross-validated in full (the screening
#: ranks; the fits decide).
SCREEN_MARGIN = 1.02
#: A compliance is kept when it lowers the cross-validated held-out error by more than this share.
MIN_GAIN = 0.01


def screen_compliance(setup: Setup, settings: solve.Settings, folds: Folds, fits, chosen: tuple[str, ...],
                      candidates) -> dict[str, float]:
    """Per candidate joint, the cross-validated held-out error (mean, mm) of ``chosen + (joint,)`` estimated
    without fitting it: each fold's fit of ``chosen`` warm-starts :data:`SCREEN_STEPS` steps of the fit with
    the candidate's compliance added (the compliances' prior scale starting where a fit starts it)."""
    meas = setup.measurements
    quick = replace(settings, max_iterations=SCREEN_STEPS, solver="gn", bounds=None)
    errors = {j: np.zeros(meas.count) for j in candidates}
    for test, (res, prob) in zip(folds.tests, fits):
        m_test = meas.select(test)
        for j in candidates:
            trial = prob.with_compliant(chosen + (j,))
            start = np.r_[res.params, 0.0]
            groups, fixed = _groups(trial)
            std = np.full(len(groups.names), np.nan)
            std[0] = res.extra["prior_std"]["metre_equivalent"]
            r = solve.fit_problem(trial, quick, lambda _m: None, groups, fixed, start, std)
            pred = tracking.predict(setup.model, r.params[trial.layout.chain], trial.frames(r.params), m_test.q,
                                    compliance_of(r, trial), setup.torque[test])
            errors[j][test] = point_errors(pred, m_test).mean(1)
    return {j: float(e.mean()) for j, e in errors.items()}


@dataclass(frozen=True)
class ComplianceChoice:
    """What ``--compliance auto`` chose: the joints, the cross-validation of the chain with them, and the
    scores (mean held-out mm) of every set cross-validated in full and of every candidate screened."""

    joints: tuple[str, ...]
    cv: dict
    cross_validated_mm: dict[str, float]
    screened_mm: dict[str, float]


def choose_compliance(setup: Setup, settings: solve.Settings, k: int = 5, say=None,
                      folds: Folds | None = None) -> ComplianceChoice:
    """The joints whose compliance lowers the cross-validated error: greedy forward selection, each joint kept
    only if it lowers the mean held-out error by more than :data:`MIN_GAIN`. Each round screens every candidate
    from the folds' current fits (:func:`screen_compliance`) and cross-validates in full only those within
    :data:`SCREEN_MARGIN` of the best that the screening expects to gain: the same joints as a full
    cross-validation of every candidate, at the cost of a few."""
    say = say or (lambda _m: None)
    folds = folds or Folds.make(setup, settings, k)
    fits = fold_fits(setup, settings, folds)
    cv = cross_validate(setup, settings, (), folds=folds, fits=fits)
    chosen: tuple[str, ...] = ()
    current = float(cv["heldout_mm_calibrated"].mean())
    full, screened = {"none": current}, {}
    candidates = list(loaded_joints(setup))
    while candidates:
        guess = screen_compliance(setup, settings, folds, fits, chosen, candidates)
        screened.update({",".join(chosen + (j,)): v for j, v in guess.items()})
        best_guess = min(guess.values())
        tries = [j for j in candidates if guess[j] <= SCREEN_MARGIN * best_guess and guess[j] < (1 - MIN_GAIN) * current]
        trials = {}
        for j in sorted(tries, key=guess.get):
            f = fold_fits(setup, settings, folds, chosen + (j,))
            c = cross_validate(setup, settings, chosen + (j,), folds=folds, fits=f)
            trials[j] = (float(c["heldout_mm_calibrated"].mean()), f, c)
            full[",".join(chosen + (j,))] = trials[j][0]
        if not trials:
            break
        best = min(trials, key=lambda j: trials[j][0])
        if trials[best][0] >= (1 - MIN_GAIN) * current:
            break
        current, fits, cv = trials[best]
        chosen += (best,)
        candidates.remove(best)
        say(f"compliance of {best}: cross-validated error {current:.3f} mm")
    return ComplianceChoice(chosen, cv, full, screened)


#: A nominal chain off the measurements by more than this factor times what a bend of the prior's starting size
#: (:data:`poecal.estimation.prior.START_STD` per joint origin) leaves at the measured postures is suspect: the
#: input mistakes poecal can test are tried, and one that explains it is an error.
MISFIT_FACTOR = 2.5
#: Beyond this factor times that size no bend explains the misfit, whether or not a tested mistake does.
GROSS_FACTOR = 6.0


def nominal_rms_mm(model: Model, meas: data.Measurements, settings: solve.Settings | None = None) -> float:
    """The RMS position error (mm) of the nominal chain with its least-squares tracker frame and marker body."""
    frames = frames_fit(model, meas, settings or TRACKER_SETTINGS)
    pred = tracking.predict(model, model.nominal, frames, meas.q)
    return float(np.sqrt(np.mean(point_errors(pred, meas) ** 2)))


def bend_rms_mm(model: Model, meas: data.Measurements, settings: solve.Settings | None = None) -> float:
    """The RMS position error (mm) that a bend of the chain leaves at the measured postures, on average over
    bends of :data:`poecal.estimation.prior.START_STD` per joint-origin component (independent), after the best
    tracker frame and marker body took up what they can, with the stated noise: what "a bent arm" means for
    this chain's size and these postures."""
    settings = settings or TRACKER_SETTINGS
    prob = tracking.TrackerProblem.build(model, meas, settings.sigma_trans_m, settings.sigma_rot_rad)
    L = prob.layout
    P = len(L.names)
    G = np.zeros((P, P))
    for sl in prob.chunks():  # the positions' Gauss-Newton matrix, chunk by chunk
        J = prob.raw(prob.nominal, rows=sl)[1]
        J = (J[:, 3:, :] if L.kind == "pose" else J).reshape(-1, P)
        G += J.T @ J
    c, f = np.arange(L.chain.stop), np.arange(L.chain.stop, L.marker.stop)
    schur = G[np.ix_(c, c)] - G[np.ix_(c, f)] @ np.linalg.pinv(G[np.ix_(f, f)]) @ G[np.ix_(f, c)]
    tau = np.where(is_rotation(L.names[L.chain]), prior_mod.START_STD[1], prior_mod.START_STD[0])
    points = meas.count * (meas.points.shape[1] if meas.points is not None else 1)
    return float(np.sqrt(np.sum(np.diag(schur) * tau**2) / points + 3 * settings.sigma_trans_m**2) * 1e3)


def diagnose(setup: Setup, inputs: TrackerInputs, settings: solve.Settings | None = None) -> tuple[list[str], list[str]]:
    """Likely causes of a nominal misfit, each tried on the data: joint angles in degrees, positions in
    millimetres, (poses) quaternions w x y z, or the marker on an earlier link of the chain: (the variants that
    at least halve the error, best first; the causes the data cannot test)."""
    meas, model = setup.measurements, setup.model
    base = nominal_rms_mm(model, meas, settings)
    chain = setup.chain
    angular = np.array([setup.description.joints[j].type != "prismatic" for j in chain.joint_names])
    deg = np.array(meas.q, float)
    deg[:, angular] *= np.pi / 180
    candidates = [("the joint angles are degrees (poecal reads radians)", replace(meas, q=deg), model)]
    if meas.points is not None:
        candidates.append(("the marker points are millimetres (give metres)", replace(meas, points=meas.points * 1e-3),
                           model))
    else:
        mm = meas.poses.copy()
        mm[:, :3, 3] *= 1e-3
        candidates.append(("the poses' positions are millimetres (give metres)", replace(meas, poses=mm), model))
        q = np.asarray(lie.quat_from_matrix(meas.poses[:, :3, :3])).reshape(-1, 4)
        wxyz = meas.poses.copy()
        wxyz[:, :3, :3] = np.asarray(lie.matrix_from_quat(q[:, [1, 2, 3, 0]])).reshape(-1, 3, 3)
        candidates.append(("the quaternions are w x y z, not x y z w (reorder the columns to qx qy qz qw)",
                           replace(meas, poses=wxyz), model))
    for k, j in enumerate(chain.joint_names[:-1]):  # the marker on the link after joint k
        link = setup.description.joints[j].child
        try:
            m = urdf.build_model(setup.description, {"arm": (inputs.base, link)}, inputs.freeze)
        except InputError:
            continue
        names = m.chains["arm"].joint_names
        sub = replace(meas, q=meas.q[:, [chain.joint_names.index(n) for n in names]], joint_names=names)
        candidates.append((f"the marker is on {link!r}, not {inputs.tool!r} (give {option('tool', link)})", sub, m))
    tried = []
    for why, mv, mdl in candidates:
        try:
            tried.append((why, nominal_rms_mm(mdl, mv, settings)))
        except (InputError, SolveError, np.linalg.LinAlgError):
            continue
    found = [f"{why} (read so, the nominal fit is {e:.3g} mm RMS off instead of {base:.3g} mm)"
             for why, e in sorted(tried, key=lambda x: x[1]) if e < base / 2]
    return found, ["joint columns in another order or of another robot", "a wrong base or tool link",
                   "rows of the joints and of the tracker that are not the same posture"]


def check_nominal(setup: Setup, inputs: TrackerInputs, accept: bool = False, settings: solve.Settings | None = None
                  ) -> str | None:
    """Whether the nominal chain, with its least-squares tracker frame and marker body, is as far off the
    measurements as a bent arm can be (:func:`bend_rms_mm`): within :data:`MISFIT_FACTOR` times that, nothing;
    beyond it, a one-line error when a tested input mistake explains the misfit (:func:`diagnose`) or it is
    beyond :data:`GROSS_FACTOR` times that, else a warning's text (so also with ``accept``)."""
    meas = setup.measurements
    rms = nominal_rms_mm(setup.model, meas, settings)
    bend = bend_rms_mm(setup.model, meas, settings)
    if rms <= MISFIT_FACTOR * bend:
        return None
    found, untested = diagnose(setup, inputs, settings)
    size = (f"with its best tracker frame and marker body the nominal chain is {rms:.3g} mm RMS off, "
            f"{rms / bend:.2g}x what a bend of {prior_mod.START_STD[0] * 1e3:g} mm / "
            f"{prior_mod.START_STD[1] * 1e3:g} mrad per joint origin leaves at these postures ({bend:.3g} mm)")
    if not found and rms <= GROSS_FACTOR * bend:
        return (f"{meas.path}: {size}; none of the input mistakes poecal can test explains it (degrees, "
                "millimetres, the marker on another link), so it is calibrated as a strongly bent arm; if it is "
                f"not one, check: {'; '.join(untested)}")
    text = (f"{meas.path}: the data contradict the model: {size}; likely causes: {'; '.join(found + untested)}")
    if accept:
        return text
    raise MisfitError(f"{text}; fix the input, or keep this result with {option('accept_misfit')}")


def loaded_joints(setup: Setup) -> tuple[str, ...]:
    """The chain's joints that gravity loads in some posture (a compliance can only show there)."""
    return tuple(j for j, t in zip(setup.chain.joint_names, np.abs(setup.torque).max(0)) if t > 1e-6)


def chain_result(result: solve.Result, prob: tracking.TrackerProblem) -> solve.Result:
    """The result restricted to the chain's own parameters (the URDF's), the frames' and compliances' information
    eliminated."""
    L = prob.layout
    keep = np.zeros(len(L.names), bool)
    keep[L.chain] = True
    A = replace(prob, prior_w=None).linearise(result.params).A
    return solve.restrict(result, A, keep, L.names[L.chain])


def result_information(result: solve.Result, prob: tracking.TrackerProblem) -> np.ndarray:
    """The square-root information of the chain's parameters with the frames (and compliances) eliminated (their
    Schur complement), at the result."""
    L = prob.layout
    keep = np.zeros(len(L.names), bool)
    keep[L.chain] = True
    return identify.schur_information(replace(prob, prior_w=None).linearise(result.params).A, keep)


def frames_table(frames: dict, base: dict) -> dict:
    rows = []
    for fit_name, fr in (("calibrated", frames), ("nominal", base)):
        rows.append((fit_name, "tracker", np.asarray(lie.log(fr["X"]))))
        if "markers" in fr:
            for k, m in enumerate(fr["markers"]):
                rows.append((fit_name, f"marker_{k + 1}", np.r_[0.0, 0.0, 0.0, m]))
        else:
            rows.append((fit_name, "marker", np.asarray(lie.log(fr["Y"]))))
    cols = {"fit": np.array([r[0] for r in rows]), "frame": np.array([r[1] for r in rows])}
    for k, c in enumerate(("wx", "wy", "wz", "vx", "vy", "vz")):
        cols[c] = np.array([r[2][k] for r in rows])
    return cols


def frames_from_table(cols: Mapping[str, np.ndarray], fit_name: str) -> dict:
    """The frames of ``frames_fitted.parquet`` for the ``calibrated`` or ``nominal`` fit."""
    sel = np.asarray(cols["fit"]).astype(str) == fit_name
    fr = np.asarray(cols["frame"]).astype(str)[sel]
    xi = np.column_stack([np.asarray(cols[c], float)[sel] for c in ("wx", "wy", "wz", "vx", "vy", "vz")])
    out = {"X": np.asarray(lie.exp(xi[list(fr).index("tracker")]))}
    markers = [k for k, f in enumerate(fr) if f.startswith("marker_")]
    if markers:
        out["markers"] = xi[markers, 3:]
    else:
        out["Y"] = np.asarray(lie.exp(xi[list(fr).index("marker")]))
    return out
