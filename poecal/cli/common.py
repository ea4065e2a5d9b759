"""What the commands share: the argument types, the option parsers, the argument groups (robot, solver, walk,
monitor) and the printed summaries. Every default is read from the library's option classes."""

from __future__ import annotations

import argparse
import math
import sys

from ..errors import PoecalError, render

__all__ = ["FLAGS", "SOLVER_HELP", "number", "positive", "non_negative", "count", "parse_joint_values", "parse_freeze", "parse_change",
           "parse_stiffness",
           "parse_clock_offset", "parse_odometry_scale", "parse_tolerance", "format_tolerance", "say",
           "add_robot_arguments", "robot_spec", "add_solver_arguments", "settings", "add_walk_arguments",
           "walk_source", "add_monitor_arguments", "monitor_options", "print_summary", "directions_lines"]

#: Library option name -> command-line flag, for error and warning messages.
FLAGS = {
    "epsilon_m": "--epsilon", "strategy": "--pairs", "max_span_s": "--max-span", "odometry": "--odometry",
    "interpolation": "--interpolation", "bandwidth_s": "--bandwidth", "clock_offset_s": "--clock-offset",
    "clock_offset_search_s": "--clock-offset-search", "contacts": "--contacts",
    "contact_threshold": "--contact-threshold", "min_phase_s": "--min-phase", "margin_s": "--margin",
    "freeze": "--freeze", "time_unit": "--time-unit", "solver": "--solver", "bounds": "--bounds",
    "prior": "--prior", "prior_groups": "--prior-groups", "loss": "--loss", "max_std": "--max-std", "sigma_rot_rad": "--noise-std",
    "sigma_trans_m": "--noise-std", "damping_matrix": "--damping", "accept_misfit": "--accept-misfit",
    "prefix": "--prefix", "pose_frames": "--pose-frames", "tool": "--tool", "base": "--base",
    "compliance": "--compliance", "contact": "--contact", "same_tracker": "--same-tracker", "truth": "--truth",
    "deform_seed": "--deform-seed", "folds": "--folds", "out": "--out", "fresh": "--fresh",
    "odometry_scale": "--odometry-scale", "stiffness": "--stiffness", "odometry_frame": "--odometry-frame",
    "sole_drift": "--sole-drift", "actual": "--actual", "wrenches": "--wrenches", "workers": "--workers",
}

_LENGTH = {"mm": 1e-3, "m": 1.0, "cm": 1e-2}
_ANGLE = {"mrad": 1e-3, "rad": 1.0, "deg": math.pi / 180}


def number(text: str) -> float:
    """A finite number (argparse type): ``nan`` and ``inf`` are refused."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(v):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return v


def positive(text: str) -> float:
    v = number(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be positive")
    return v


def non_negative(text: str) -> float:
    v = number(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must not be negative")
    return v


def count(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must not be negative")
    return v


def parse_joint_values(items, flag: str, unit: str) -> dict[str, float]:
    """``JOINT=VALUE ...`` as ``{joint: value}`` (finite numbers); anything else is a one-line error naming
    ``flag`` and ``unit``."""
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name:
                raise ValueError
            out[name] = number(value)
        except (ValueError, argparse.ArgumentTypeError):
            raise PoecalError(f"{flag} {item!r}: expected JOINT=VALUE ({unit})") from None
    return out


def parse_freeze(items) -> dict[str, float]:
    return parse_joint_values(items, "--freeze", "radians or metres")


def parse_stiffness(items):
    """``--stiffness K`` (every chain joint) or ``--stiffness JOINT=K ...`` [N m/rad]; None: rigid. The values are
    checked by :class:`poecal.physics.engine.PhysicsOptions`, the joints by :func:`poecal.physics.engine.build`."""
    if not items:
        return None
    if len(items) == 1 and "=" not in items[0]:
        try:
            return number(items[0])
        except argparse.ArgumentTypeError:
            raise PoecalError(f"--stiffness {items[0]!r}: expected a number of N m/rad, or JOINT=VALUE ...") from None
    return parse_joint_values(items, "--stiffness", "N m/rad, or one number for every joint")


def parse_change(at_s, items) -> tuple[float, dict[str, float]] | None:
    """``--change-at T --change JOINT.vx=0.003 ...`` as ``(T, {name: amount})``."""
    if not items and at_s is None:
        return None
    if not items or at_s is None:
        raise PoecalError("give both --change-at SECONDS and --change JOINT.COMPONENT=AMOUNT ...")
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or "." not in name:
            raise PoecalError(f"--change {item!r}: write JOINT.COMPONENT=AMOUNT, e.g. L_KneePitch.vx=0.003 (m, rad)")
        try:
            out[name.strip()] = number(value)
        except argparse.ArgumentTypeError as e:
            raise PoecalError(f"--change {item!r}: {e}; write e.g. L_KneePitch.vx=0.003 (m, rad)") from None
    return float(at_s), out


def parse_clock_offset(text: str) -> tuple[float, bool]:
    """'0.03' -> (0.03, False): a known lag; 'auto' -> (0.0, True): estimate it."""
    if text.strip().lower() == "auto":
        return 0.0, True
    try:
        return number(text), False
    except argparse.ArgumentTypeError:
        raise PoecalError(f"--clock-offset {text!r}: give the camera clock's lag in seconds (e.g. 0.03) or auto") \
            from None


def parse_odometry_scale(args) -> tuple[float, bool]:
    """--odometry-scale '1.02' -> (1.02, False): a known scale; 'auto' -> (1.0, True): estimate it."""
    text = getattr(args, "odometry_scale", None) or "1"
    if text.strip().lower() == "auto":
        return 1.0, True
    try:
        return positive(text), False
    except argparse.ArgumentTypeError:
        raise PoecalError(f"--odometry-scale {text!r}: give the odometry's translations over the real ones (e.g. "
                          "1.02) or auto") from None


def parse_tolerance(text: str, option: str) -> tuple[float, float]:
    """'10mm,20mrad' -> (0.01 m, 0.02 rad); units mm, cm, m and mrad, rad, deg, in either order."""
    trans = rot = None
    for tok in text.replace(" ", "").split(","):
        for unit in sorted({**_LENGTH, **_ANGLE}, key=len, reverse=True):
            if tok.endswith(unit):
                try:
                    v = float(tok[: -len(unit)])
                except ValueError:
                    break
                if unit in _ANGLE:
                    rot = v * _ANGLE[unit]
                else:
                    trans = v * _LENGTH[unit]
                break
        else:
            raise PoecalError(f"{option} {text!r}: cannot read {tok!r}; write e.g. {option} 10mm,20mrad")
    if trans is None or rot is None or not (0 < trans < math.inf and 0 < rot < math.inf):
        raise PoecalError(f"{option} {text!r}: give a positive finite length and angle, e.g. {option} 10mm,20mrad")
    return trans, rot


def format_tolerance(trans_m: float, rot_rad: float) -> str:
    """The inverse of :func:`parse_tolerance`: ``(2e-4, 1e-4)`` -> ``'0.2mm,0.1mrad'``.

    >>> format_tolerance(5e-4, 1e-3)
    '0.5mm,1mrad'
    """
    return f"{trans_m * 1e3:.12g}mm,{rot_rad * 1e3:.12g}mrad"


def say(message: str) -> None:
    """Progress on standard error, the library's option names as this command line's flags."""
    print(f"  {render(message, FLAGS)}", file=sys.stderr)


def add_robot_arguments(parser, freeze_help: str = "joints held at a value (torso, neck)") -> None:
    """The robot setup of a walking command: a shipped robot or a folder with robot.json (``--robot``), or the URDF,
    the soles, the camera, the pelvis and frozen joints; a flag given beside ``--robot`` overrides its setup."""
    parser.add_argument("--robot", default=None, metavar="NAME|DIR",
                        help="a shipped robot setup (poecal robots: dyros_jet, talos, g1, jvrc1, icub) or a folder "
                             "with robot.json; instead of --urdf --left-foot --right-foot --camera")
    parser.add_argument("--urdf", default=None, help="the robot's URDF (or --robot NAME|DIR)")
    parser.add_argument("--left-foot", default=None, help="left sole link")
    parser.add_argument("--right-foot", default=None, help="right sole link")
    parser.add_argument("--camera", default=None, help="camera link whose poses the odometry gives")
    parser.add_argument("--pelvis", default=None, help="pelvis link for support detection (default: where the legs "
                                                       "meet)")
    parser.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help=freeze_help)


def robot_spec(args):
    """The :class:`poecal.geometry.robot.RobotSpec` of ``--robot`` with the flags given beside it, or of the flags."""
    from dataclasses import replace
    from pathlib import Path

    from .. import datasets
    from ..geometry.robot import RobotSpec

    given = {"urdf": Path(args.urdf) if args.urdf else None, "left_foot": args.left_foot,
             "right_foot": args.right_foot, "camera": args.camera, "pelvis": args.pelvis}
    freeze = parse_freeze(args.freeze)
    if getattr(args, "robot", None):
        spec = datasets.robot_spec(args.robot)
        return replace(spec, **{k: v for k, v in given.items() if v is not None}, freeze={**spec.freeze, **freeze})
    missing = [f"--{k.replace('_', '-')}" for k in ("urdf", "left_foot", "right_foot", "camera") if not given[k]]
    if missing:
        raise PoecalError(f"give the robot: --robot NAME|DIR (a shipped setup or a folder with robot.json), or "
                          f"{' '.join(missing)}")
    return RobotSpec(given["urdf"], given["left_foot"], given["right_foot"], given["camera"], given["pelvis"], freeze)


#: The help of every command's ``--solver``.
SOLVER_HELP = "gn: Gauss-Newton; lm: Levenberg-Marquardt; ipopt: IPOPT"


def add_solver_arguments(parser, defaults, noise_help: str, prior_example: str = "2mm,5mrad",
                         loss_help: str | None = None, noise_from_data: bool = False) -> None:
    """How a fit is solved (a :class:`poecal.options.Settings`; ``defaults`` the command's own)."""
    from .. import options

    parser.add_argument("--solver", default=defaults.solver, choices=options.SOLVERS,
                        help=SOLVER_HELP + " (with --bounds)")
    parser.add_argument("--bounds", default=None, help="box around nominal, e.g. 10mm,20mrad (ipopt)")
    parser.add_argument("--prior", default="auto",
                        help="Gaussian prior on the deviations from nominal: auto (its scale chosen by the data) or "
                             f"a fixed std, e.g. {prior_example}")
    parser.add_argument("--prior-groups", default=defaults.prior_groups, choices=options.PRIOR_GROUPS,
                        help="auto prior: one scale (rotations at a "
                             f"{options.LEVER_M:g} m lever), translations and rotations apart, or one per joint")
    parser.add_argument("--loss", default=defaults.loss, choices=options.LOSSES,
                        help=loss_help or "l2: least squares; huber, cauchy: robust to outlying pairs")
    stated = format_tolerance(defaults.sigma_trans_m, defaults.sigma_rot_rad)
    parser.add_argument("--noise-std", default=None if noise_from_data else stated,
                        help=noise_help + (f" (default {stated}, its ratio of rotation to translation the walk's "
                                           "where that is far off)" if noise_from_data else ""))
    parser.add_argument("--max-std", type=positive, default=None,
                        help="truncate instead of a prior: identify a direction only if its std is at most this "
                             f"[mm-equivalent], e.g. {options.DEFAULT_MAX_STD * 1e3:g}; the others stay at nominal")
    parser.add_argument("--damping", default=defaults.damping_matrix, choices=options.DAMPING,
                        help="paper eq. 28 D")


def settings(args, defaults):
    """The :class:`poecal.options.Settings` of the solver arguments, the others as ``defaults``."""
    from dataclasses import replace

    noise = (parse_tolerance(args.noise_std, "--noise-std") if args.noise_std is not None
             else (defaults.sigma_trans_m, defaults.sigma_rot_rad))
    prior = None if args.prior.strip().lower() == "auto" else parse_tolerance(args.prior, "--prior")
    return replace(defaults,
                   solver=args.solver, sigma_rot_rad=noise[1], sigma_trans_m=noise[0],
                   bounds=parse_tolerance(args.bounds, "--bounds") if args.bounds else None, prior=prior,
                   loss=args.loss, max_std=args.max_std * 1e-3 if args.max_std is not None else None,
                   prior_groups=args.prior_groups, damping_matrix=args.damping)


def add_walk_arguments(parser) -> None:
    """The options that name a walk's logs: files, or a ROS 2 bag with its topics."""
    parser.add_argument("--joints", default=None, help="joint log: CSV or Parquet, 'time' + one column per joint")
    parser.add_argument("--poses", default=None, help="camera poses: TUM, or CSV/Parquet with TUM columns")
    parser.add_argument("--bag", default=None, help="instead of --joints/--poses: a ROS 2 bag (folder, .mcap or .db3)")
    parser.add_argument("--joint-topic", default="/joint_states", help="bag: sensor_msgs/JointState topic")
    parser.add_argument("--pose-topic", default="/vo/pose",
                        help="bag: PoseStamped, Odometry or TFMessage (/tf) topic of the camera's poses")
    parser.add_argument("--pose-frames", nargs=2, metavar=("PARENT", "CHILD"), default=None,
                        help="bag, TFMessage poses: the transform PARENT -> CHILD (the camera)")


def walk_source(args):
    """(joints, poses, bag) from --joints/--poses or --bag with its topics."""
    from pathlib import Path

    from ..walking.rosbag import BagSource

    if args.bag:
        if args.joints or args.poses:
            raise PoecalError("give --bag, or --joints and --poses, not both")
        return None, None, BagSource(Path(args.bag), args.joint_topic, args.pose_topic,
                                     tuple(args.pose_frames) if args.pose_frames else None)
    if not (args.joints and args.poses):
        raise PoecalError("give the walk: --joints JOINTS.csv and --poses CAMERA.tum, or --bag BAG")
    return Path(args.joints), Path(args.poses), None


def add_monitor_arguments(parser, whose: str = "") -> None:
    """``--false-alarm`` and ``--windows`` of the monitor (``poecal monitor`` and its generated C)."""
    from ..estimation.monitoring import MonitorOptions

    defaults = MonitorOptions()
    parser.add_argument("--false-alarm", type=positive, default=defaults.false_alarm,
                        help=f"false-alarm probability per support phase{whose}")
    parser.add_argument("--windows", type=count, nargs="+", default=list(defaults.windows),
                        help=f"phases in each test window{whose} (short: large changes fast; long: small changes)")


def monitor_options(args):
    from ..estimation.monitoring import MonitorOptions

    return MonitorOptions(false_alarm=args.false_alarm, windows=tuple(args.windows))


def print_summary(summ, out) -> None:
    """The lines ``poecal calibrate`` and ``poecal demo`` print of a walking calibration's summary
    (:class:`poecal.outputs.summary.WalkingSummary`)."""
    print(f"pairs            left {summ.pairs['left']}, right {summ.pairs['right']}")
    for line in directions_lines(summ.fit):
        print(line)
    print(f"rms error        position {summ.rms_err_pos_mm_before:.4g} -> {summ.rms_err_pos_mm_after:.4g} mm, "
          f"orientation {summ.rms_err_rot_mrad_before:.4g} -> {summ.rms_err_rot_mrad_after:.4g} mrad")
    scale = summ.extra.get("odometry_scale") or {}
    if scale.get("estimated"):
        print(f"odometry scale   {scale['scale']:.4f} +- {scale['std']:.4f} (estimated: the camera's translations "
              "over the robot's)")
    if summ.clock_offset.get("estimated"):
        c = summ.clock_offset
        print(f"clock offset     camera lags {c['offset_s'] * 1e3:.2f} +- {c['std_s'] * 1e3:.2f} ms "
              "(estimated; profile in clock_offset.parquet)")
    print(f"solver           {summ.fit.solver}: {summ.fit.solver_status} after {summ.fit.iterations} iterations, "
          f"{summ.fit.solve_time_s:.2f} s (the whole job {summ.wall_time_s:.2f} s, after start-up)")
    print(f"wrote            {out}/calibrated.urdf and the result tables")


def directions_lines(fit, kind: str = "walking") -> list[str]:
    """What the data decided and what the prior (or the truncation) decided, as the summary prints it
    (``fit``: a :class:`poecal.outputs.summary.FitSummary`; ``kind``: ``walking`` or ``tracker``)."""
    est = fit.estimator
    P, k, weak, invisible = fit.parameters, fit.rank, fit.unidentifiable_weak, fit.unidentifiable_structural
    if est.kind == "truncate":
        return [f"identified       {k} of {P} parameter directions (std at most "
                f"{(est.max_std_m_equivalent or 0) * 1e3:g} mm; structural rank {fit.structural_rank}, "
                f"condition {fit.condition_number:.3g})",
                f"unidentified     {invisible} structural, {weak} weakly excited by this walk (kept at nominal; "
                "names in summary.json)"]
    std = est.prior_std
    if "metre_equivalent" in std:
        scale = f"{std['metre_equivalent'] * 1e3:.3g} mm (rotations {2 * std['metre_equivalent'] * 1e3:.3g} mrad)"
    elif "translation" in std:
        scale = f"{std['translation'] * 1e3:.3g} mm, {std['rotation'] * 1e3:.3g} mrad"
    else:
        scale = f"{len(std)} scales, per joint (summary.json)"
    how = "chosen by the data (evidence)" if est.kind == "evidence" else "fixed"
    seen, blind = ("the postures see", "the tracker (the frames absorb them, or a joint's own motion)") \
        if kind == "tracker" else ("the walk sees", "relative poses")
    return [f"determined       {k} of {P} directions by the data (posterior std below half the prior's); the "
            f"prior holds {weak} {seen} weakly; {invisible} are invisible to {blind} (names in "
            "summary.json)",
            f"prior            {how}: {scale}; {est.noise_text()}"]
