"""``poecal calibrate``: the legs and the camera mount from walking logs."""

from __future__ import annotations

from pathlib import Path

from .. import options
from ..estimation import clock, odometry_frame
from ..estimation.pipeline import Inputs
from ..jobs import calibrate
from . import common

__all__ = ["add_pair_arguments", "register", "pair_options", "inputs", "run"]



def add_pair_arguments(parser) -> None:
    """How the logs become pairs (a :class:`poecal.options.PairOptions`)."""
    defaults = options.PairOptions()
    parser.add_argument("--epsilon", type=common.positive, default=defaults.epsilon_m,
                        help="support threshold, paper eq. 1 [m]")
    parser.add_argument("--pairs", default=defaults.strategy, choices=options.STRATEGIES,
                        help="consecutive frames, every pair within --max-span, or every frame of a phase against "
                             "an unknown sole pose per phase (anchored: exact for --odometry pose)")
    parser.add_argument("--max-span", type=common.positive, default=defaults.max_span_s,
                        help="span pairs: longest baseline [s]")
    parser.add_argument("--odometry", default=defaults.odometry, choices=options.ODOMETRY,
                        help="the odometry's error: per frame-to-frame increment (accumulates; span pairs weigh 1/k) "
                             "or per pose (keyframe/map-based)")
    parser.add_argument("--clock-offset", default=f"{defaults.clock_offset_s:g}",
                        help="camera clock lag behind the joint clock [s], or auto: estimate it (within "
                             "--clock-offset-search of 0)")
    parser.add_argument("--clock-offset-search", type=common.positive, default=clock.DEFAULT_SEARCH_S,
                        help="auto clock offset: search range [s]")
    parser.add_argument("--odometry-scale", default=f"{defaults.odometry_scale:g}",
                        help="the odometry's translations over the real ones (a monocular or stereo odometry a few "
                             "per cent off), divided out; or auto: estimated from the walk and the prior on the link "
                             "lengths (default 1: the odometry is taken as metric)")
    parser.add_argument("--sole-drift", type=int, default=defaults.sole_drift, metavar="DEGREE",
                        help="anchored pairs: the support sole turns within each phase as a polynomial of this degree "
                             "in time (0: it stays put, the paper's model); costs about half of what a walk "
                             "determines, pays where the sole rolls steadily (README)")
    parser.add_argument("--interpolation", default=defaults.interpolation, choices=options.INTERPOLATIONS,
                        help="how the joint log is read between its samples at the camera's stamps")
    parser.add_argument("--bandwidth", type=common.positive, default=defaults.bandwidth_s,
                        help="kernel smoothing bandwidth [s]")
    parser.add_argument("--contacts", nargs=2, metavar=("LEFT", "RIGHT"), default=defaults.contacts,
                        help="joint-log columns with contact flags or forces; override eq. 1")
    parser.add_argument("--contact-threshold", type=common.number, default=defaults.contact_threshold,
                        help="with --contacts: a foot is on the ground above this value of its column (e.g. N)")
    parser.add_argument("--min-phase", type=common.non_negative, default=defaults.min_phase_s,
                        help="drop single-support phases shorter than this [s]")
    parser.add_argument("--margin", type=common.non_negative, default=defaults.margin_s,
                        help="drop frames this close to a support switch [s]")


def register(parser) -> None:
    common.add_robot_arguments(parser)
    parser.add_argument("--odometry-frame", default=Inputs.__dataclass_fields__["odometry_frame"].default,
                        choices=options.ODOMETRY_FRAMES,
                        help="auto: find the odometry's own frame on the camera link from the walk (hand-eye) and "
                             f"calibrate on it when it is turned more than {odometry_frame.ALIGN_MIN_RAD * 1e3:g} "
                             "mrad (an optical or motion-capture frame); urdf: the odometry reports the camera link")
    common.add_walk_arguments(parser)
    parser.add_argument("--compliance", default=Inputs.__dataclass_fields__["compliance"].default,
                        choices=options.COMPLIANCE,
                        help="joint compliance of the support chain (encoder = link + tau / k): auto keeps a "
                             "joint's where cross-validation over whole phases predicts better, looked for when the "
                             "rigid fit leaves residuals above the noise; on: every loaded joint's; off: rigid")
    parser.add_argument("--contact", default=Inputs.__dataclass_fields__["contact"].default, choices=options.CONTACT,
                        help="a support sole that moves with its measured wrench (--wrenches: a soft sole or "
                             "floor; a free 6x6 matrix per foot): auto keeps it where cross-validation over whole "
                             "phases predicts better, looked for when the rigid fit leaves residuals above the "
                             "noise; on: always; off: the paper's fixed sole")
    parser.add_argument("--wrenches", default=None, metavar="FILE",
                        help="the floor's wrench on each sole in the sole's frame (CSV/Parquet: time, "
                             "left_fx_n .. left_tz_nm, right_...; or l_foot_/r_foot_ with _mx_nm): the torques the "
                             "joints hold; without it, quasi-static from the URDF's masses")
    parser.add_argument("--out", required=True, help="result folder (replaced as a whole when the run succeeds)")
    parser.add_argument("--time-unit", default=Inputs.__dataclass_fields__["time_unit"].default,
                        choices=list(options.TIME_UNITS), help="unit of both logs' stamps")
    add_pair_arguments(parser)
    common.add_solver_arguments(parser, options.Settings(),
                                "odometry noise std per residual component, e.g. 0.2mm,0.1mrad", noise_from_data=True)
    parser.add_argument("--no-report", action="store_true", help="skip report.html and its figures")
    parser.add_argument("--accept-misfit", action="store_true",
                        help="write the result even when the residuals stay far above the stated noise (with a "
                             "warning)")


def pair_options(args) -> options.PairOptions:
    offset, _ = common.parse_clock_offset(args.clock_offset)
    return options.PairOptions(
        epsilon_m=args.epsilon, strategy=args.pairs, max_span_s=args.max_span, odometry=args.odometry,
        interpolation=args.interpolation, bandwidth_s=args.bandwidth, clock_offset_s=offset,
        contacts=tuple(args.contacts) if args.contacts else None, contact_threshold=args.contact_threshold,
        min_phase_s=args.min_phase, margin_s=args.margin, odometry_scale=common.parse_odometry_scale(args)[0],
        sole_drift=args.sole_drift)


def inputs(args) -> Inputs:
    _, estimate = common.parse_clock_offset(args.clock_offset)
    joints, poses, bag = common.walk_source(args)
    return Inputs(robot=common.robot_spec(args), joints=joints, poses=poses, bag=bag, pairs=pair_options(args),
                  time_unit=args.time_unit, clock_offset_search_s=args.clock_offset_search if estimate else None,
                  estimate_odometry_scale=common.parse_odometry_scale(args)[1], odometry_frame=args.odometry_frame,
                  noise_ratio="auto" if args.noise_std is None else "stated", compliance=args.compliance,
                  wrenches=Path(args.wrenches) if args.wrenches else None, contact=args.contact)


def run(args) -> int:
    summ = calibrate.run(inputs(args), common.settings(args, options.Settings()), args.out, progress=common.say,
                         report=not args.no_report, accept_misfit=args.accept_misfit)
    common.print_summary(summ, args.out)
    return 0
