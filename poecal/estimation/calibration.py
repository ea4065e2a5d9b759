"""A walking calibration from prepared pairs: the odometry's own frame on the camera link, the walk's own noise
ratio, the camera clock's lag and the odometry's scale when asked, the fit, the per-phase test of the fixed sole,
and the checks that keep a wrong input from becoming a silently wrong result (:func:`check_misfit` with the likely
causes tried on the data by :func:`diagnose`).
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, replace
from typing import Callable

import numpy as np

from ..errors import InputError, MisfitError, PoecalWarning, SolveError, option
from ..geometry import lie
from ..geometry.robot import Robot
from ..walking import data as data_mod
from . import clock as clock_mod
from . import compliance as compliance_mod
from . import contact as contact_mod
from . import remaining as remaining_mod
from . import evaluate, solve
from . import noise_shape as noise_mod
from . import odometry_frame as frame_mod
from . import sole_motion as sole_mod
from . import scale as scale_mod
from .pipeline import PAIRS_NOTES, Inputs, Prepared, nominal_noise_scale, phase_motions, prepare, prepare_logs
from .problem import Problem

__all__ = ["Calibration", "calibrate", "fit_compliance", "walk_sole_motion", "on_frame", "settle_noise", "check_result", "diagnose",
           "check_misfit", "refusal"]

@dataclass(frozen=True, eq=False)
class Calibration:
    """A walking calibration: the pairs it was fitted on, the fit, and what was estimated or found on the way."""

    prepared: Prepared
    result: solve.Result
    clock: clock_mod.ClockOffset | None = None  # the estimated camera lag (None: the given one was used)
    scale: scale_mod.ScaleEstimate | None = None  # the estimated odometry scale (None: the given one)
    misfit: str | None = None  # the data contradict the model (accepted): why
    clock_hint: str | None = None  # the walk fits better at another camera lag than the given one: how much
    odometry_frame: frame_mod.OdometryFrame | None = None  # found (None: the URDF's camera link, as asked)
    settings: solve.Settings | None = None  # as fitted (the noise ratio the walk's where the stated was far off)
    noise: noise_mod.NoiseShape | None = None  # the noise the walk shows (with the stated kept, measured all the same)
    noise_changed: bool = False  # the stated ratio of rotation to translation noise replaced by the walk's
    sole_motion: tuple = ()  # sole_motion.PhaseMotion per single-support phase
    sole_through: str = "calibrated"  # the chain the sole was tested through (nominal where the fit is a misfit)
    compliance: compliance_mod.Compliance | None = None  # the joints' compliances (None: off)
    rigid: solve.Result | None = None  # the rigid fit, where compliance replaced it
    contact: contact_mod.Contact | None = None  # the moving soles' model (None: off)
    contact_rigid: solve.Result | None = None  # the fixed-sole fit, where the moving soles replaced it
    #: seconds per stage: reading and pairing, the odometry's frame and noise, the clock and scale, the fit, the
    #: moving soles, the compliance, and the checks (misfit, fixed sole, clock lag)
    timings_s: dict = field(default_factory=dict)

    def compliance_summary(self) -> dict:
        return _model_summary(self.compliance, self.rigid, "rigid_sigma_scale")

    def contact_summary(self) -> dict:
        return _model_summary(self.contact, self.contact_rigid, "fixed_sole_sigma_scale")

    def remaining(self) -> remaining_mod.Remaining | None:
        """What the fit leaves, against the noise the walk shows, by cause (:mod:`poecal.estimation.remaining`)."""
        moved = {m.phase for m in self.sole_motion if m.moved}
        return remaining_mod.remaining(self.prepared, self.result.params, self.settings, moved, self.noise)

    def sole_summary(self) -> dict:
        moved = sole_mod.moved_phases(list(self.sole_motion))
        return {"phases": len(self.sole_motion), "moved": len(moved), "through": self.sole_through,
                "turn_rad_limit": sole_mod.TURN_RAD, "shift_m_limit": sole_mod.shift_limit_m(self.sole_through),
                "per_phase": [m.to_json() for m in self.sole_motion]}

    def noise_summary(self) -> dict:
        out = {"mode": self.prepared.inputs.noise_ratio if self.prepared.inputs else "stated",
               "changed": self.noise_changed}
        if self.noise is not None:
            out.update(self.noise.to_json())
        return out

    def scale_summary(self) -> dict:
        out = {"value": self.prepared.options.odometry_scale, "estimated": self.scale is not None}
        if self.scale is not None:
            out.update(self.scale.to_json())
        return out


def _model_summary(model, replaced: solve.Result | None, key: str) -> dict:
    """A model's summary beside the rigid fit's (compliance, moving soles): ``{"mode": "off"}`` when it was off,
    with the residual scale of the fit it replaced under ``key``."""
    if model is None:
        return {"mode": "off"}
    out = model.to_json()
    if replaced is not None:
        out[key] = replaced.sigma_scale
    return out


def calibrate(inputs: Inputs, settings: solve.Settings, progress: Callable[[str], None] | None = None,
              accept_misfit: bool = False) -> Calibration:
    """Read the logs of ``inputs``, pair them, find the odometry's frame (applied when it is another frame than the
    camera link's) and the walk's noise ratio, estimate the clock lag and the odometry scale if asked, fit, test
    the fixed sole per phase, and check the fit against the stated noise (a :class:`MisfitError`, or with
    ``accept_misfit`` a warning)."""
    say = progress or (lambda _msg: None)
    timings, t_last = {}, [time.perf_counter()]

    def lap(stage: str) -> None:
        now = time.perf_counter()
        timings[stage] = timings.get(stage, 0.0) + now - t_last[0]
        t_last[0] = now

    if inputs.estimate_odometry_scale and settings.estimator == "truncate":
        raise InputError(f"{option('odometry_scale', 'auto')} is estimated through the prior on the link lengths; "
                         f"not with {option('max_std')} (truncation): drop it, or give the scale")
    say(f"reading {inputs.robot.urdf.name}, {inputs.describe()}")
    note = PAIRS_NOTES.get((inputs.pairs.strategy, inputs.pairs.odometry))
    if note:
        say(f"note: {note}")
    prep = prepare(inputs)
    wrenches = None
    if inputs.wrenches is not None:  # read and checked before any fit: a wrong file is said at once
        wrenches = data_mod.read_wrenches(inputs.wrenches, inputs.time_unit)
        compliance_mod.check_wrenches(prep, wrenches)
    lap("read_and_pair")
    c = prep.walking.summary["pairs"]
    say(f"{c['left']} left / {c['right']} right pairs; building the residual functions (first run of a robot "
        "takes a few seconds)")
    frame = frame_mod.estimate(prep) if inputs.odometry_frame == "auto" else None
    if frame is not None:
        say(frame.describe())
    spec, as_read = prep.robot.spec, prep  # the likely causes of a misfit are tried on the walk as read
    if frame is not None and frame.applied:
        prep = on_frame(prep, frame, spec)
    stated = settings  # the likely causes of a misfit are told apart at the stated noise, not the walk's own
    settings, noise, changed = settle_noise(prep, settings, say)
    if frame is not None and frame.applied:
        first = solve.fit(prep.model, prep.observations, settings)
        frame = frame_mod.refine(prep, first.params, frame, spec)
        say(f"found again through the legs calibrated on it: {frame.describe()}")
        prep = on_frame(prep, frame, spec)
    lap("frame_and_noise")
    clock = None
    if inputs.clock_offset_search_s is not None:
        clock = clock_mod.estimate_clock_offset(prep, settings, inputs.clock_offset_search_s, say)
        say(f"clock offset: camera lags {clock.offset_s * 1e3:.2f} +- {clock.std_s * 1e3:.2f} ms; pairs again there")
        prep = prepare_logs(prep.robot, prep.joints, prep.poses, replace(inputs.pairs, clock_offset_s=clock.offset_s),
                            inputs, prep.walking.summary.get("source"))
    scale_found = None
    if inputs.estimate_odometry_scale:
        scale_found = scale_mod.estimate(prep.model, prep.walking, settings, start=inputs.pairs.odometry_scale)
        say(f"odometry scale: {scale_found.scale:.4f} +- {scale_found.std:.4f} (the evidence's maximum); pairs "
            "again at it")
        prep = prepare_logs(prep.robot, prep.joints, prep.poses,
                            replace(prep.options, odometry_scale=scale_found.scale), inputs,
                            prep.walking.summary.get("source"))
    lap("clock_and_scale")
    try:
        result = solve.fit(prep.model, prep.observations, settings, progress=say)
    except SolveError as e:  # nothing determined: a misfit far above the noise is the likelier story
        at_nominal = nominal_noise_scale(prep.robot, prep.joints, prep.poses, prep.options, settings)
        if at_nominal > 10 * evaluate.MISFIT_SCALE:
            raise MisfitError(f"the data contradict the model: the residuals are {at_nominal:.3g}x the stated noise "
                              f"and no calibration explains them; likely causes: {'; '.join(diagnose(as_read, stated))}"
                              ) from None
        raise e from None
    check_result(result)
    lap("fit")
    comp, rigid = None, None
    if inputs.compliance != "off":
        prep, result, comp, rigid = fit_compliance(prep, result, settings, inputs.compliance, wrenches, say)
    lap("compliance")
    # the soles moving with their load, on the link angles the compliances leave
    prep, result, moving, fixed = contact_mod.fit(prep, result, settings, inputs.contact, wrenches, say=say)
    lap("contact")
    misfit = check_misfit(prep, result, settings, accept=True, stated=stated, as_read=as_read)
    if misfit and moving is not None and moving.kept:
        misfit = contact_mod.in_misfit(misfit, result, fixed)
    # the fixed sole tested through the calibrated chain, unless that chain is itself a misfit (it may have
    # swallowed the sole's motion into the kinematics): then through the nominal one
    through = "nominal" if misfit else "calibrated"
    noise = noise or noise_mod.estimate(*phase_motions(prep))  # once, for the sole's test and what is left
    motion = walk_sole_motion(prep, None if misfit else result.params, noise)
    hint = None
    if clock is None:  # a lag the user did not give and did not ask to estimate: is the clock plausible?
        hint = clock_mod.lag_hint(prep, settings)
        if hint:
            warnings.warn(hint, PoecalWarning, stacklevel=2)
    said = sole_mod.describe(motion)
    if said and not hint:  # a camera lag moves every sole the model sees: the lag is the news then
        warnings.warn(said, PoecalWarning, stacklevel=2)
    if misfit and not accept_misfit:
        raise MisfitError(refusal(misfit))
    if misfit:
        warnings.warn(misfit, PoecalWarning, stacklevel=2)
    lap("checks")
    return Calibration(prep, result, clock, scale_found, misfit, hint, frame, settings, noise, changed,
                       tuple(motion), through, comp, rigid, moving, fixed, timings)


def fit_compliance(prep: Prepared, result: solve.Result, settings: solve.Settings, mode: str,
                   wrenches: data_mod.WrenchLog | None, say: Callable[[str], None]
                   ) -> tuple[Prepared, solve.Result, compliance_mod.Compliance, solve.Result | None]:
    """The joints' compliance (:mod:`poecal.estimation.compliance`) after the rigid fit ``result``, loaded by the
    measured ``wrenches`` (checked by :func:`~poecal.estimation.compliance.check_wrenches`) or quasi-static: ``on`` fits
    every loaded joint's, ``auto`` the joints cross-validation keeps, and only looks when the rigid fit leaves
    residuals above :data:`~poecal.estimation.compliance.TRIGGER_SCALE` times the noise (or a URDF with masses).
    Returns the pairs with the link angles (the encoders' less the deflections), the links' result, the
    compliances and the rigid result they replaced (None if they did not)."""
    source = "wrench" if wrenches is not None else "inertial"

    def none(note):
        return prep, result, compliance_mod.Compliance(mode, source, (), (), (), None, note), None

    if mode == "auto" and not prep.robot.description.inertials:
        return none("the URDF has no <inertial> masses")
    if mode == "auto" and result.sigma_scale <= compliance_mod.TRIGGER_SCALE:
        return none(f"the rigid fit's residuals are {result.sigma_scale:.3g}x the noise: nothing left to explain")
    tau = compliance_mod.torques(prep, wrenches)
    scores, note = None, None
    if mode == "on":
        compliant = compliance_mod.candidates(prep, tau)
        if not compliant:
            note = f"no joint holds a torque that varies by {compliance_mod.MIN_TORQUE_NM} N m or more"
    else:
        compliant, scores, note = compliance_mod.choose(prep, settings, tau, say)
    if not compliant:
        say(f"compliance: none kept ({note})")
        return prep, result, compliance_mod.Compliance(mode, source, (), (), (), scores, note), None
    obs = compliance_mod.observations(prep, compliant, tau)
    full = solve.fit(prep.model, obs, settings, progress=say)
    prob = Problem.build(prep.model, obs, settings.sigma_rot_rad, settings.sigma_trans_m, None, settings.compiled)
    P = prep.model.n_params
    values, std = tuple(map(float, full.params[P:])), tuple(map(float, full.std[P:]))
    comp = compliance_mod.Compliance(mode, source, tuple(compliant), values, std, scores, None)
    say("compliance: " + ", ".join(f"{j} {1 / c:.3g} N m/rad" if c > 0 else f"{j} {c:.3g} rad/N m"
                                   for j, c in zip(compliant, values)))
    links = compliance_mod.link_result(full, prob)
    return compliance_mod.on_link_angles(prep, dict(zip(compliant, values)), tau), links, comp, result


def walk_sole_motion(prep: Prepared, params: np.ndarray | None, noise: noise_mod.NoiseShape | None = None
                     ) -> list[sole_mod.PhaseMotion]:
    """The per-phase test of the fixed sole (:mod:`poecal.estimation.sole_motion`) at ``params``, against the noise
    the walk shows (found here if not given)."""
    if noise is None:
        noise = noise_mod.estimate(*phase_motions(prep))
    # taken per pose: frame-to-frame odometry's small increments accumulate to far less than the limits in a stance
    rot, trans = noise.per_pose() if np.isfinite(noise.rot_rad) else (0.0, 0.0)
    return sole_mod.phases(prep, params, rot, trans)


def on_frame(prep: Prepared, frame: frame_mod.OdometryFrame, spec) -> Prepared:
    """``prep``'s walk again on the robot of ``spec`` with the odometry's ``frame`` as its camera."""
    robot = Robot.load(frame_mod.apply(spec, frame), prep.robot.description)
    with warnings.catch_warnings():  # the same logs again: their warnings were said
        warnings.simplefilter("ignore", PoecalWarning)
        return prepare_logs(robot, prep.joints, prep.poses, prep.options, prep.inputs,
                            prep.walking.summary.get("source"))


def settle_noise(prep: Prepared, settings: solve.Settings, say: Callable[[str], None]
                 ) -> tuple[solve.Settings, noise_mod.NoiseShape | None, bool]:
    """The settings with the walk's ratio of rotation to translation noise where the stated one is far off
    (:func:`poecal.estimation.noise_shape.settle`; unless the inputs say the noise was stated)."""
    if prep.inputs is not None and prep.inputs.noise_ratio != "auto":
        return settings, None, False
    noise = noise_mod.estimate(*phase_motions(prep))
    stated = settings.sigma_rot_rad / settings.sigma_trans_m
    settled, changed = noise_mod.settle(settings, noise)
    if changed:
        say(f"the walk's noise is {noise.ratio_rad_per_m:.3g} mrad per mm of rotation to translation (its "
            f"successive residual differences: {noise.rot_rad * 1e3:.3g} mrad, {noise.trans_m * 1e3:.3g} mm), the "
            f"stated {stated:.3g}: weighting the fit with the walk's ({option('sigma_trans_m')} fixes it)")
    return settled, noise, changed


def check_result(result: solve.Result) -> None:
    if result.status == "stalled" and not result.cost_final < result.cost_initial:
        raise SolveError(f"the {result.solver} solver stalled without reducing the cost "
                         f"({result.cost_initial:.6g}); try {option('solver', 'lm')} or ipopt, or check the data")


def diagnose(prep: Prepared, settings: solve.Settings) -> list[str]:
    """Likely causes of a misfit, each tried on the data: the residuals at nominal if the quaternions were
    w x y z, the legs' joint columns (or the contact columns) swapped, the positions in millimetres, or the camera
    lagging (or leading)
    by up to 0.1 s; a variant that halves them is named first, then the causes the data cannot test."""
    robot, joints, poses, o = prep.robot, prep.joints, prep.poses, prep.options

    def scale(j=joints, p=poses, opts=o):
        try:
            return nominal_noise_scale(robot, j, p, opts, settings)
        except InputError:
            return float("inf")

    base = scale()
    T = poses.T_world_camera
    q = np.asarray(lie.quat_from_matrix(T[:, :3, :3])).reshape(-1, 4)  # w x y z as read (file x y z w)
    wxyz = T.copy()
    wxyz[:, :3, :3] = np.asarray(lie.matrix_from_quat(q[:, [1, 2, 3, 0]])).reshape(-1, 3, 3)
    mm = T.copy()
    mm[:, :3, 3] *= 1e-3
    left, right = robot.model.chains["left"].joint_names, robot.model.chains["right"].joint_names
    swap = {a: b for a, b in zip(left, right) if a != b} | {b: a for a, b in zip(left, right) if a != b}
    cols = [joints.joint_names.index(swap.get(j, j)) for j in joints.joint_names]
    swapped = replace(joints, q=joints.q[:, cols])
    candidates = [
        ("the poses' quaternions are w x y z, not x y z w (reorder the columns to qx qy qz qw)",
         scale(p=replace(poses, T_world_camera=wxyz))),
        ("the left and right legs' joint columns are swapped", scale(j=swapped)),
        ("the poses' positions are millimetres (poses are metres)", scale(p=replace(poses, T_world_camera=mm))),
    ]
    if o.contacts is not None:  # the left foot's contact column given as the right one's
        candidates.append((f"the {option('contacts')} columns are swapped (give the left foot's first)",
                           scale(opts=replace(o, contacts=(o.contacts[1], o.contacts[0])))))
    lags = [(d, scale(opts=replace(o, clock_offset_s=o.clock_offset_s + d)))
            for d in (-0.1, -0.05, -0.02, 0.02, 0.05, 0.1)]
    d, best = min(lags, key=lambda x: x[1])
    candidates.append((f"the camera clock is off by about {d * 1e3:+.0f} ms (give "
                       f"{option('clock_offset_s', 'auto')})", best))
    found = [f"{why} (read so, the residuals at nominal are {s:.2g}x the stated noise instead of {base:.2g}x)"
             for why, s in sorted(candidates, key=lambda x: x[1]) if s < base / 2]
    rolled = sole_mod.describe(walk_sole_motion(prep, None))
    if rolled:
        found.append(rolled.replace(" (summary.json sole_motion)", " (through the nominal chain)"))
    generic = ["a wrong camera link (the odometry's frame is another link)", "a wrong URDF or foot links",
               "odometry noise far above the stated (give the real one with "
               f"{option('sigma_trans_m')})"]
    return found + generic


def check_misfit(prep: Prepared, result: solve.Result, settings: solve.Settings, accept: bool = False,
                 stated: solve.Settings | None = None, as_read: Prepared | None = None) -> str | None:
    """A one-line error when the data contradict the model far beyond the stated noise: the calibrated
    residuals stay far above it, or the fit needs joint origins moved implausibly far (or, with ``accept``,
    the same text as a warning to record); None when the fit is consistent. The likely causes are tried on the
    walk ``as_read`` (before the odometry's frame was applied) at the ``stated`` noise (defaults: ``prep``,
    ``settings``)."""
    change = evaluate.largest_change_m(prep.model.nominal, result.params)
    prior_m = (result.extra.get("prior_std") or {}).get("metre_equivalent", 0.0) \
        if result.extra.get("estimator") == "evidence" else 0.0
    if (result.sigma_scale <= evaluate.MISFIT_SCALE and change <= evaluate.MAX_CHANGE_M
            and prior_m <= evaluate.MAX_PRIOR_STD_M):
        return None
    causes = diagnose(as_read or prep, stated or settings)
    if result.sigma_scale > evaluate.MISFIT_SCALE:
        what = f"after calibration the residuals are {result.sigma_scale:.3g}x the stated noise (about 1 expected)"
    else:
        what = (f"explaining them needs a joint origin moved by {change * 1e3:.0f} mm(-equivalent)"
                + (f" and a prior of {prior_m * 1e3:.0f} mm" if prior_m > evaluate.MAX_PRIOR_STD_M else "")
                + ", far beyond a bent robot")
    text = f"the data contradict the model: {what}; likely causes: {'; '.join(causes)}"
    if accept:
        return text
    raise MisfitError(refusal(text))


def refusal(misfit: str) -> str:
    """The error of a misfit not accepted: what it is and the way out."""
    return f"{misfit}; fix the input, or keep this result with {option('accept_misfit')}"
