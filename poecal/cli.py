"""poecal's command line: argument parsing only; the work is done by the library.

Choices and defaults come from the library; an error is printed as one line, its option references rendered
as this command line's flags (:data:`FLAGS`); a warning as one ``poecal: warning:`` line.
"""

from __future__ import annotations

import argparse
import errno
import math
import os
import sys
import warnings

from . import __version__
from .errors import PoecalError, PoecalWarning, render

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
    "compliance": "--compliance", "folds": "--folds", "out": "--out", "fresh": "--fresh",
    "odometry_scale": "--odometry-scale",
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


def parse_freeze(items) -> dict[str, float]:
    out = {}
    for item in items or []:
        name, sep, value = item.partition("=")
        try:
            if not sep or not name:
                raise ValueError
            out[name] = number(value)
        except (ValueError, argparse.ArgumentTypeError):
            raise PoecalError(f"--freeze {item!r}: expected JOINT=VALUE (radians or metres)") from None
    return out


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


def _say(message: str) -> None:
    print(f"  {render(message, FLAGS)}", file=sys.stderr)


# ----------------------------------------------------------------------------------------------------------------
# commands


def _pair_options(args):
    from .options import PairOptions

    offset, _ = parse_clock_offset(args.clock_offset)
    return PairOptions(
        epsilon_m=args.epsilon, strategy=args.pairs, max_span_s=args.max_span, odometry=args.odometry,
        interpolation=args.interpolation, bandwidth_s=args.bandwidth, clock_offset_s=offset,
        contacts=tuple(args.contacts) if args.contacts else None, contact_threshold=args.contact_threshold,
        min_phase_s=args.min_phase, margin_s=args.margin, odometry_scale=parse_odometry_scale(args)[0])


def _settings(args):
    from .options import Settings

    noise = parse_tolerance(args.noise_std, "--noise-std")
    prior = None if args.prior.strip().lower() == "auto" else parse_tolerance(args.prior, "--prior")
    return Settings(
        solver=args.solver, sigma_rot_rad=noise[1], sigma_trans_m=noise[0],
        bounds=parse_tolerance(args.bounds, "--bounds") if args.bounds else None, prior=prior, loss=args.loss,
        max_std=args.max_std * 1e-3 if args.max_std is not None else None, prior_groups=args.prior_groups,
        damping_matrix=args.damping)


def cmd_calibrate(args) -> int:
    """Calibrate the legs and camera mount from walking logs."""
    from pathlib import Path

    from .geometry.robot import RobotSpec
    from .jobs import calibrate

    _, estimate = parse_clock_offset(args.clock_offset)
    spec = RobotSpec(Path(args.urdf), args.left_foot, args.right_foot, args.camera, args.pelvis,
                     parse_freeze(args.freeze))
    joints, poses, bag = walk_source(args)
    inputs = calibrate.Inputs(robot=spec, joints=joints, poses=poses, bag=bag, pairs=_pair_options(args),
                              time_unit=args.time_unit,
                              clock_offset_search_s=args.clock_offset_search if estimate else None,
                              estimate_odometry_scale=parse_odometry_scale(args)[1])
    summ = calibrate.run(inputs, _settings(args), args.out, progress=_say, report=not args.no_report,
                         accept_misfit=args.accept_misfit)
    print_summary(summ, args.out)
    return 0


def walk_source(args):
    """(joints, poses, bag) from --joints/--poses or --bag with its topics."""
    from pathlib import Path

    from .walking.rosbag import BagSource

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
    from .jobs.monitor import MonitorOptions

    defaults = MonitorOptions()
    parser.add_argument("--false-alarm", type=positive, default=defaults.false_alarm,
                        help=f"false-alarm probability per support phase{whose}")
    parser.add_argument("--windows", type=count, nargs="+", default=list(defaults.windows),
                        help=f"phases in each test window{whose} (short: large changes fast; long: small changes)")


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


def print_summary(summ: dict, out) -> None:
    print(f"pairs            left {summ['pairs']['left']}, right {summ['pairs']['right']}")
    for line in directions_lines(summ):
        print(line)
    print(f"rms error        position {summ['rms_err_pos_mm_before']:.4g} -> {summ['rms_err_pos_mm_after']:.4g} mm, "
          f"orientation {summ['rms_err_rot_mrad_before']:.4g} -> {summ['rms_err_rot_mrad_after']:.4g} mrad")
    scale = summ.get("odometry_scale") or {}
    if scale.get("estimated"):
        print(f"odometry scale   {scale['scale']:.4f} +- {scale['std']:.4f} (estimated: the camera's translations "
              "over the robot's)")
    clock = summ.get("clock_offset") or {}
    if clock.get("estimated"):
        print(f"clock offset     camera lags {clock['offset_s'] * 1e3:.2f} +- {clock['std_s'] * 1e3:.2f} ms "
              "(estimated; profile in clock_offset.parquet)")
    print(f"solver           {summ['solver']}: {summ['solver_status']} after {summ['iterations']} iterations, "
          f"{summ['solve_time_s']:.2f} s (the whole job {summ['wall_time_s']:.2f} s)")
    print(f"wrote            {out}/calibrated.urdf and the result tables")


def directions_lines(summ: dict) -> list[str]:
    """What the data decided and what the prior (or the truncation) decided, as the summary prints it."""
    est = summ.get("estimator") or {"kind": "truncate"}
    P, k, weak, invisible = summ["parameters"], summ["rank"], summ["unidentifiable_weak"], \
        summ["unidentifiable_structural"]
    if est["kind"] == "truncate":
        return [f"identified       {k} of {P} parameter directions (std at most "
                f"{est.get('max_std_m_equivalent', 0) * 1e3:g} mm; structural rank {summ['structural_rank']}, "
                f"condition {summ['condition_number']:.3g})",
                f"unidentified     {invisible} structural, {weak} weakly excited by this walk (kept at nominal; "
                "names in summary.json)"]
    std = est["prior_std"]
    if "metre_equivalent" in std:
        scale = f"{std['metre_equivalent'] * 1e3:.3g} mm (rotations {2 * std['metre_equivalent'] * 1e3:.3g} mrad)"
    elif "translation" in std:
        scale = f"{std['translation'] * 1e3:.3g} mm, {std['rotation'] * 1e3:.3g} mrad"
    else:
        scale = f"{len(std)} scales, per joint (summary.json)"
    how = "chosen by the data (evidence)" if est["kind"] == "evidence" else "fixed"
    seen, blind = ("the postures see", "the tracker (the frames absorb them, or a joint's own motion)") \
        if summ.get("kind") == "tracker" else ("the walk sees", "relative poses")
    return [f"determined       {k} of {P} directions by the data (posterior std below half the prior's); the "
            f"prior holds {weak} {seen} weakly; {invisible} are invisible to {blind} (names in "
            "summary.json)",
            f"prior            {how}: {scale}; noise {est['noise_scale']:.3g} x the stated"]


def cmd_calibrate_tracker(args) -> int:
    """Calibrate a fixed-base chain from a tracker's measurements of a marker on its tool."""
    from pathlib import Path

    from .jobs import tracker

    inputs = tracker.TrackerInputs(Path(args.urdf), args.base, args.tool, Path(args.measurements),
                                   parse_freeze(args.freeze), compliance=args.compliance,
                                   gravity=tuple(args.gravity), folds=args.folds)
    summ = tracker.run(inputs, _settings(args), args.out, progress=_say, report=not args.no_report,
                       accept_misfit=args.accept_misfit)
    cv = summ["cross_validation"]
    print(f"postures         {summ['postures']}, {summ['measured']} measured")
    for line in directions_lines(summ):
        print(line)
    print(f"training error   {summ['rms_err_pos_mm_before']:.4g} -> {summ['rms_err_pos_mm_after']:.4g} mm rms")
    print(f"{cv['folds']}-fold held out  (nominal chain with its frames fitted on the same folds -> calibrated)")
    for key, label in (("heldout_pos_mm", "postures [mm]"), ("pairs_pos_mm", "pairs [mm]"),
                       ("heldout_rot_mrad", "postures [mrad]")):
        if key in cv:
            c = cv[key]
            print(f"  {label:15s} mean {c['nominal_mean']:.3f} -> {c['calibrated_mean']:.3f}, rms "
                  f"{c['nominal_rms']:.3f} -> {c['calibrated_rms']:.3f}, max {c['nominal_max']:.3f} -> "
                  f"{c['calibrated_max']:.3f}")
    worst = ", ".join(f"row {w['row']} {w['heldout_mm']:.2f} mm" for w in summ["worst_postures"][:3])
    print(f"worst postures   {worst} (held out)")
    if summ["compliance"]["joints"]:
        print("compliance       " + ", ".join(f"{j} {v:.3g} rad/(N m)" for j, v in
                                              summ["compliance"]["values_rad_per_Nm"].items()))
    print(f"verdict          {summ['verdict']}")
    print(f"wrote            {args.out}/calibrated.urdf, frames_fitted.parquet and the result tables "
          f"(the whole job {summ['wall_time_s']:.1f} s)")
    return 0


def cmd_validate(args) -> int:
    """Predict new data with a result: tracker measurements, or a new walk."""
    from pathlib import Path

    from .jobs import validate

    walk = None
    if args.joints or args.poses or args.bag:
        if args.measurements:
            raise PoecalError("give --measurements (a tracker result) or a walk (a walking result), not both")
        joints, poses, bag = walk_source(args)
        walk = validate.WalkSource(joints, poses, bag, args.time_unit)
    elif not args.measurements:
        raise PoecalError("give what to validate on: --measurements M.csv (a tracker result), or --joints J "
                          "--poses P or --bag B (a walking result)")
    out = validate.run(args.result, Path(args.measurements) if args.measurements else None, walk, progress=_say,
                       out=args.out)
    what = f"{out['postures']} postures" if out["kind"] == "tracker" else \
        f"{out['pairs']['left'] + out['pairs']['right']} pairs of the new walk"
    print(f"validated        {what}")
    print(f"{'':17s}{'nominal':>24s}   {'calibrated':>24s}")
    for key, label in (("err_pos_mm", "position [mm]"), ("err_rot_mrad", "rotation [mrad]"),
                       ("pairs_pos_mm", "pairs, tracker-free [mm]")):
        if key in out:
            a, b = out[key]["nominal"], out[key]["calibrated"]
            fmt = lambda s: f"{s['mean']:.3f} / {s['rms']:.3f} / {s['max']:.3f}"  # noqa: E731
            print(f"  {label:24s} {fmt(a):>16s}   {fmt(b):>24s}   (mean / rms / max)")
    if out.get("note"):
        print(f"note             {out['note']}")
    print(f"wrote            {out['table']}")
    return 0


def cmd_demo(args) -> int:
    """The paper's experiment end to end on the shipped DYROS-JET model."""
    from .jobs import demo

    summ = demo.run(args.out, duration_s=args.duration, seed=args.seed, solver=args.solver, progress=_say,
                    plan=args.plan)
    print_summary(summ, args.out)
    if args.plan:
        print(f"{'relative position error':26s} {'nominal':>10s} {'from the walk':>14s} {'from the plan':>14s}")
        for k, v in summ["evaluation"].items():
            plan_mm = f"{v['calibrated_from_plan_mm']:8.3f} mm" if "calibrated_from_plan_mm" in v else ""
            print(f"  {k:24s} {v['nominal_mm']:8.3f} mm {v['calibrated_mm']:11.3f} mm {plan_mm:>14s}")
        print(f"plan             {args.out}/plan/ (motion.csv, plan.json, plan.png)")
    else:
        print(f"{'relative position error':26s} {'nominal':>10s} {'calibrated':>11s}")
        for k, v in summ["evaluation"].items():
            print(f"  {k:24s} {v['nominal_mm']:8.3f} mm {v['calibrated_mm']:8.3f} mm")
    print(f"report           {args.out}/report.html (total {summ['wall_time_s']:.1f} s)")
    return 0


def cmd_report(args) -> int:
    from .outputs import report

    print(f"wrote {report.render(args.dir)}")
    return 0


def cmd_study_run(args) -> int:
    from .jobs import study

    spec = study.load(args.study)
    n_total = len(study.trials(spec))
    ran = study.run(spec, args.out, workers=args.workers, scheduler=args.scheduler, progress=not args.quiet,
                    fresh=args.fresh)
    print(f"study {spec['name']}: {ran} trial(s) run now, {n_total - ran} already finished; results in {args.out}")
    return 0


def cmd_study_summarize(args) -> int:
    from .jobs import study

    table = study.summarize(args.dir, plot=not args.no_plots)
    print(study.printed_table(table))
    print("(medians over the trials; interquartile ranges and more columns in the CSV)")
    print(f"wrote {args.dir}/_summary/summary.csv" + ("" if args.no_plots else " and effect_*.png"))
    return 0


def cmd_codegen(args) -> int:
    from .jobs import deploy, monitor

    opts = monitor.MonitorOptions(false_alarm=args.false_alarm, windows=tuple(args.windows))
    written = deploy.generate_for_result(args.result, args.out, prefix=args.prefix, monitor=opts,
                                          progress=_say)
    print(f"wrote {len(written)} files to {args.out}: " + ", ".join(p.name for p in written))
    print(f"build: make -C {args.out} && {args.out}/example")
    header = next((p for p in written if p.name.endswith("_monitor.h")), None)
    if header is not None:
        print(f"monitor: {header} (init/update/solve); replay a walk: make -C {args.out} && "
              f"{args.out}/monitor_replay < PAIRS.txt (its format: the top of monitor_replay.c)")
    return 0


def cmd_chain(args) -> int:
    """Print the local-POE chain between two URDF links and its nominal parameters."""
    import numpy as np

    from .geometry import urdf

    robot = urdf.load(args.urdf)
    chain = urdf.build_chain(robot, args.start, args.end, parse_freeze(args.freeze), name="chain")
    print(f"{robot.name}: {args.start} -> {args.end}, {chain.n_joints} joints, {chain.n_params} parameters")
    for i, name in enumerate(chain.joint_names):
        print(f"  joint {i + 1:2d} {name:24s} screw {np.array2string(chain.screws[i] + 0.0, precision=3)}")
    for b, xi in chain.unpack(chain.nominal).items():
        print(f"  block {b:28s} xi = {np.array2string(xi, precision=5, suppress_small=True)}")
    T = chain.fk(np.zeros(chain.n_joints))
    print(f"  g(0) translation [m]: {np.array2string(T[:3, 3], precision=5)}")
    return 0


def cmd_simulate(args) -> int:
    """Simulate a walk of the actual robot and write its logs in poecal's input formats."""
    from dataclasses import replace

    from . import simulate as sim_mod
    from .jobs import simulation
    from .options import PairOptions

    gait = sim_mod.Gait(pattern=args.pattern, duration_s=args.duration, radius_m=args.radius,
                        step_length_m=args.step_length, step_height_m=args.step_height, tilt_rad=args.tilt,
                        joint_rate_hz=args.joint_rate, camera_rate_hz=args.camera_rate)
    noise = replace(sim_mod.Noise.preset(args.noise), outlier_fraction=args.outliers,
                    encoder_std_rad=args.encoder_noise, encoder_resolution_rad=args.encoder_resolution,
                    clock_offset_s=args.clock_offset)
    what = f"the motion {args.motion}" if args.motion else f"{gait.pattern} walk, {gait.duration_s:g} s"
    print(f"simulating {what}, noise {args.noise}, seed {args.seed} ...", file=sys.stderr)
    bag = None
    if args.format == "bag":
        bag = simulation.BagFormat(args.bag_storage, args.pose_type, args.stamp_start)
    done = simulation.run(args.robot, gait, noise, args.seed, args.actual, args.out,
                          PairOptions(epsilon_m=args.epsilon, clock_offset_s=args.clock_offset), bag=bag,
                          motion=args.motion, change=parse_change(args.change_at, args.change))
    sim = done.simulation
    print(f"wrote {args.out}: {sim.joint_time_s.size} joint samples at {sim.joint_rate_hz:g} Hz, "
          f"{sim.camera_time_s.size} camera frames at {sim.camera_rate_hz:g} Hz")
    print(f"single-support pairs (eps = {args.epsilon} m): left {done.pairs['left']}, right {done.pairs['right']}")
    print("joint range [rad]: " + ", ".join(f"{k} {v:.3f}" for k, v in sim.joint_ranges().items()))
    return 0


def cmd_monitor(args) -> int:
    """Replay a walk against a calibrated result: change detection and re-estimation per support phase."""
    from .jobs import monitor, validate

    joints, poses, bag = walk_source(args)
    opts = monitor.MonitorOptions(false_alarm=args.false_alarm, windows=tuple(args.windows))
    summ = monitor.run(args.result, validate.WalkSource(joints, poses, bag, args.time_unit), args.out, opts,
                       progress=_say)
    print(f"phases           {summ['phases']} single-support phases, {summ['per_phase_ms']:.1f} ms each")
    if summ["alarms"]:
        for a in summ["alarms"]:
            print(f"alarm            t = {a['t_s']:.1f} s: {', '.join(a['joints']) or 'no single joint named'}")
        if summ["refused"]:
            print(f"poecal: warning: {summ['refused']}", file=sys.stderr)
            print(f"wrote            {args.out}/recalibrated.urdf (the result's model: the re-estimate was refused), "
                  "monitor.parquet")
        else:
            print(f"wrote            {args.out}/recalibrated.urdf (re-estimated after the last alarm), monitor.parquet")
    else:
        print(f"no change        the walk agrees with the result; {args.out}/recalibrated.urdf is its model")
    return 0


def plan_options_defaults():
    from .jobs.plan import PlanOptions

    return PlanOptions()


def cmd_plan(args) -> int:
    """Design a calibration motion and write the plan folder."""
    from pathlib import Path

    from .geometry.robot import RobotSpec
    from .jobs import plan
    from .walking.motion import Feet

    spec = RobotSpec(Path(args.urdf), args.left_foot, args.right_foot, args.camera, args.pelvis,
                     parse_freeze(args.freeze))
    opts = plan.PlanOptions(duration_s=args.duration, seed=args.seed, velocity_rad_s=args.velocity,
                            acceleration_rad_s2=args.acceleration, limit_margin_rad=args.limit_margin,
                            feet=Feet(args.sole[0], args.sole[1], args.balance_margin),
                            camera_rate_hz=args.camera_rate, rate_hz=args.rate, epsilon_m=args.epsilon,
                            stance_s=args.stance, refine_passes=args.refine)
    summ = plan.run(spec, opts, args.out, progress=_say)
    pred = summ["predicted"]
    print(f"wrote {args.out}: motion.csv ({summ['duration_s']:.1f} s at {summ['rate_hz']:g} Hz), plan.json, plan.png")
    print("predicted random-configuration error (RMS): nominal {:.2f} mm, a walk of the same duration {:.2f} mm "
          "({} directions determined), the plan {:.2f} mm ({} directions)".format(
              pred["nominal"]["random_rms_mm"], pred["walk"]["random_rms_mm"], pred["walk"]["determined"],
              pred["plan"]["random_rms_mm"], pred["plan"]["determined"]))
    print(f"simulate it: poecal simulate --robot {args.out} --motion {Path(args.out) / 'motion.csv'} --actual random "
          "--out SIM")
    return 0


# ----------------------------------------------------------------------------------------------------------------
# the parser


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors: ``poecal calibrate: error: ...; see poecal calibrate --help``."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message}; see {self.prog} --help\n")


def build_parser() -> argparse.ArgumentParser:
    from . import options

    p = _Parser(prog="poecal", description="Humanoid kinematic calibration from walking logs.")
    p.add_argument("--version", action="version", version=f"poecal {__version__}")
    sub = p.add_subparsers(dest="command", required=True, parser_class=_Parser)
    c = sub.add_parser("chain", help="show the local-POE chain between two links of a URDF")
    c.add_argument("--urdf", required=True)
    c.add_argument("--from", dest="start", required=True, help="start link (e.g. the sole)")
    c.add_argument("--to", dest="end", required=True, help="end link (e.g. the camera)")
    c.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help="hold joints at a value")
    c.set_defaults(func=cmd_chain)

    d = sub.add_parser("demo", help="the paper's experiment end to end (simulate, calibrate, evaluate, report)")
    d.add_argument("--out", default="poecal-demo", help="result folder (default: ./poecal-demo)")
    d.add_argument("--duration", type=positive, default=15.0, help="walk duration [s]")
    d.add_argument("--seed", type=count, default=1, help="the simulation's random seed (a whole number >= 0)")
    d.add_argument("--solver", default="gn", choices=options.SOLVERS)
    d.add_argument("--plan", action="store_true",
                   help="also plan a calibration motion of the same duration and calibrate from it (side by side)")
    d.set_defaults(func=cmd_demo)

    r = sub.add_parser("report", help="(re)generate report.html and the PNG figures of a result folder")
    r.add_argument("dir")
    r.set_defaults(func=cmd_report)

    st = sub.add_parser("study", help="systematic studies: run a grid of seeded trials, summarize the results")
    st_sub = st.add_subparsers(dest="study_command", required=True, parser_class=_Parser)
    sr = st_sub.add_parser("run", help="run a study file's unfinished trials")
    sr.add_argument("study", help="study file (TOML), e.g. studies/noise.toml")
    sr.add_argument("--out", required=True, help="results folder (one Parquet file per trial)")
    sr.add_argument("--workers", type=count, default=max(1, (os.cpu_count() or 1)), help="local processes")
    sr.add_argument("--scheduler", default=None, help="Dask scheduler address, e.g. tcp://HOST:8786")
    sr.add_argument("--quiet", action="store_true", help="no progress bar")
    sr.add_argument("--fresh", action="store_true",
                    help="if --out holds trials of another study definition (an edited grid), remove them and start "
                         "again (without it such a folder is refused: one folder, one definition)")
    sr.set_defaults(func=cmd_study_run)
    ss = st_sub.add_parser("summarize", help="grouped tables and plots of a results folder")
    ss.add_argument("dir")
    ss.add_argument("--no-plots", action="store_true")
    ss.set_defaults(func=cmd_study_summarize)

    g = sub.add_parser("codegen", help="generate C code of a calibration result (forward kinematics, residual, "
                                       "and for a walking calibration the on-board monitor)")
    g.add_argument("--result", required=True, help="folder written by poecal calibrate or poecal demo")
    g.add_argument("--out", required=True, help="folder for the C sources")
    g.add_argument("--prefix", default="poecal", help="prefix of the C symbols (sanitised)")
    add_monitor_arguments(g, " of the generated monitor (as poecal monitor)")
    g.set_defaults(func=cmd_codegen)

    defaults = options.PairOptions()
    k = sub.add_parser("calibrate", help="calibrate legs and camera mount from joint and camera logs")
    k.add_argument("--urdf", required=True)
    add_walk_arguments(k)
    k.add_argument("--left-foot", required=True, help="left sole link")
    k.add_argument("--right-foot", required=True, help="right sole link")
    k.add_argument("--camera", required=True, help="camera link whose poses the odometry gives")
    k.add_argument("--pelvis", default=None, help="pelvis link for support detection (default: where the legs meet)")
    k.add_argument("--out", required=True)
    k.add_argument("--time-unit", default="s", choices=list(options.TIME_UNITS), help="unit of both logs' stamps")
    k.add_argument("--epsilon", type=positive, default=options.DEFAULT_EPSILON_M,
                   help="support threshold, paper eq. 1 [m]")
    k.add_argument("--solver", default="gn", choices=options.SOLVERS)
    k.add_argument("--bounds", default=None, help="box around nominal, e.g. 10mm,20mrad (ipopt)")
    k.add_argument("--prior", default="auto",
                   help="Gaussian prior on the deviations from nominal: auto (its scale chosen by the data) or a "
                        "fixed std, e.g. 2mm,5mrad")
    k.add_argument("--prior-groups", default=options.Settings().prior_groups, choices=options.PRIOR_GROUPS,
                   help="auto prior: one scale (rotations at a 0.5 m lever), translations and rotations apart, or "
                        "one per joint")
    k.add_argument("--loss", default="l2", choices=options.LOSSES)
    k.add_argument("--pairs", default=defaults.strategy, choices=options.STRATEGIES,
                   help="consecutive frames, every pair within --max-span, or every frame of a phase against an "
                        "unknown sole pose per phase (anchored: exact for --odometry pose)")
    k.add_argument("--max-span", type=positive, default=defaults.max_span_s, help="span pairs: longest baseline [s]")
    k.add_argument("--odometry", default=defaults.odometry, choices=options.ODOMETRY,
                   help="the odometry's error: per frame-to-frame increment (accumulates; span pairs weigh 1/k) "
                        "or per pose (keyframe/map-based)")
    k.add_argument("--clock-offset", default="0", help="camera clock lag behind the joint clock [s], or auto: "
                                                      "estimate it (within --clock-offset-search of 0)")
    k.add_argument("--clock-offset-search", type=positive, default=0.2, help="auto clock offset: search range [s]")
    k.add_argument("--odometry-scale", default="1",
                   help="the odometry's translations over the real ones (a monocular or stereo odometry a few per "
                        "cent off), divided out; or auto: estimated from the walk and the prior on the link lengths "
                        "(default 1: the odometry is taken as metric)")
    k.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help="joints held at a value (torso, neck)")
    k.add_argument("--noise-std", default="0.2mm,0.1mrad",
                   help="odometry noise std per residual component, e.g. 0.2mm,0.1mrad")
    k.add_argument("--max-std", type=positive, default=None,
                   help="truncate instead of a prior: identify a direction only if its std is at most this "
                        f"[mm-equivalent], e.g. {options.DEFAULT_MAX_STD * 1e3:g}; the others stay at nominal")
    k.add_argument("--damping", default="identity", choices=options.DAMPING, help="paper eq. 28 D")
    k.add_argument("--interpolation", default=defaults.interpolation, choices=options.INTERPOLATIONS)
    k.add_argument("--bandwidth", type=positive, default=None, help="kernel smoothing bandwidth [s]")
    k.add_argument("--contacts", nargs=2, metavar=("LEFT", "RIGHT"), default=None,
                   help="joint-log columns with contact flags or forces; override eq. 1")
    k.add_argument("--contact-threshold", type=number, default=defaults.contact_threshold)
    k.add_argument("--min-phase", type=non_negative, default=defaults.min_phase_s,
                   help="drop single-support phases shorter than this [s]")
    k.add_argument("--margin", type=non_negative, default=defaults.margin_s,
                   help="drop frames this close to a support switch [s]")
    k.add_argument("--no-report", action="store_true", help="skip report.html and its figures")
    k.add_argument("--accept-misfit", action="store_true",
                   help="write the result even when the residuals stay far above the stated noise (with a warning)")
    k.set_defaults(func=cmd_calibrate)

    t = sub.add_parser("calibrate-tracker",
                       help="calibrate a fixed-base chain (an arm; camera -> hand) from a tracker's postures")
    t.add_argument("--urdf", required=True)
    t.add_argument("--base", required=True, help="the chain's base link (the tracker frame is fitted in it)")
    t.add_argument("--tool", required=True, help="the link that carries the marker (its offset is fitted)")
    t.add_argument("--measurements", required=True,
                   help="CSV or Parquet, one row per posture: a column per chain joint and marker points "
                        "x1,y1,z1[,x2,...] or a pose x,y,z,qx,qy,qz,qw (metres, tracker frame)")
    t.add_argument("--out", required=True)
    t.add_argument("--solver", default="gn", choices=options.SOLVERS)
    t.add_argument("--bounds", default=None, help="box around nominal, e.g. 10mm,20mrad (ipopt)")
    t.add_argument("--prior", default="auto", help="auto (its scale chosen by the data) or a fixed std, e.g. 5mm,10mrad")
    t.add_argument("--prior-groups", default=options.Settings().prior_groups, choices=options.PRIOR_GROUPS)
    t.add_argument("--loss", default="huber", choices=options.LOSSES,
                   help="huber by default: real postures include a few that disagree with the rest")
    t.add_argument("--noise-std", default="0.5mm,1mrad",
                   help="tracker noise std per coordinate (and per rotation component, poses)")
    t.add_argument("--max-std", type=positive, default=None, help="truncate instead of a prior [mm-equivalent]")
    t.add_argument("--damping", default="identity", choices=options.DAMPING)
    t.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help="joints held at a value")
    t.add_argument("--compliance", default="off", choices=["off", "on", "auto"],
                   help="joint compliance under gravity (URDF inertials): off, on (every loaded joint), or auto "
                        "(the joints cross-validation keeps; slower)")
    t.add_argument("--gravity", nargs=3, type=number, default=(0.0, 0.0, -1.0), metavar=("X", "Y", "Z"),
                   help="gravity's direction in the base link")
    t.add_argument("--folds", type=int, default=5, help="cross-validation folds over the postures")
    t.add_argument("--no-report", action="store_true", help="skip report.html and its figures")
    t.add_argument("--accept-misfit", action="store_true",
                   help="write the result even when the nominal chain is centimetres off (with a warning)")
    t.set_defaults(func=cmd_calibrate_tracker)

    v = sub.add_parser("validate", help="predict new data with a result: tracker postures or a new walk")
    v.add_argument("--result", required=True, help="a folder written by calibrate, calibrate-tracker or demo")
    v.add_argument("--measurements", default=None, help="tracker result: new postures (the M.csv format)")
    add_walk_arguments(v)
    v.add_argument("--time-unit", default="s", choices=list(options.TIME_UNITS), help="walk: unit of the stamps")
    v.add_argument("--out", default=None,
                   help="folder for the validation (validation.parquet, validation.json); default: validation.parquet "
                        "inside the result folder (give --out for a read-only result)")
    v.set_defaults(func=cmd_validate)

    s = sub.add_parser("simulate", help="simulate a walk and its joint and camera logs")
    s.add_argument("--robot", required=True, help="a shipped robot (dyros_jet) or a folder with robot.json")
    s.add_argument("--pattern", default="circle", choices=options.PATTERNS)
    s.add_argument("--duration", type=positive, default=15.0, help="seconds")
    s.add_argument("--radius", type=positive, default=1.0, help="circle radius [m]")
    s.add_argument("--step-length", type=positive, default=0.12, help="footstep to footstep [m]")
    s.add_argument("--step-height", type=positive, default=0.10, help="swing foot lift [m]")
    s.add_argument("--tilt", type=non_negative, default=0.0, help="pelvis roll/pitch oscillation amplitude [rad]")
    s.add_argument("--joint-rate", type=positive, default=200.0, help="Hz")
    s.add_argument("--camera-rate", type=positive, default=30.0, help="Hz")
    s.add_argument("--noise", default="paper", choices=options.NOISE_PRESETS)
    s.add_argument("--outliers", type=non_negative, default=0.0, help="fraction of increments with a gross error")
    s.add_argument("--encoder-noise", type=non_negative, default=0.0, help="encoder noise std [rad]")
    s.add_argument("--encoder-resolution", type=non_negative, default=0.0, help="encoder quantisation step [rad]")
    s.add_argument("--clock-offset", type=number, default=0.0, help="camera clock lag [s]")
    s.add_argument("--actual", default="table", choices=["table", "random"],
                   help="actual model: the robot's actual_parameters table, or a seeded random perturbation")
    s.add_argument("--epsilon", type=positive, default=options.DEFAULT_EPSILON_M,
                   help="support threshold for the printed pair count [m]")
    s.add_argument("--seed", type=count, default=1, help="random seed of the deformation and the noise (>= 0)")
    s.add_argument("--format", default="files", choices=["files", "bag"],
                   help="files: joints.csv and camera.tum; bag: also bag/, a ROS 2 bag of both")
    s.add_argument("--bag-storage", default="mcap", choices=["mcap", "sqlite3"])
    s.add_argument("--pose-type", default="PoseStamped", choices=["PoseStamped", "Odometry", "TFMessage"])
    s.add_argument("--stamp-start", type=number, default=0.0,
                   help="bag: stamps start here [s] (ROS time, e.g. 1.7e9; the CSV/TUM keep 0)")
    s.add_argument("--change-at", type=non_negative, default=None, help="the robot changes at this time [s]")
    s.add_argument("--change", nargs="+", default=None, metavar="JOINT.COMPONENT=AMOUNT",
                   help="with --change-at: joint-origin changes, e.g. L_KneePitch.vx=0.003 (m) R_HipRoll.wx=0.005 (rad)")
    s.add_argument("--motion", default=None,
                   help="execute a planned motion (motion.csv of poecal plan; --robot its folder) instead of walking")
    s.add_argument("--out", required=True)
    s.set_defaults(func=cmd_simulate)

    mo = sub.add_parser("monitor", help="replay a walk against a result: change detection, re-estimation")
    mo.add_argument("--result", required=True, help="folder written by poecal calibrate or poecal demo")
    add_walk_arguments(mo)
    mo.add_argument("--time-unit", default="s", choices=list(options.TIME_UNITS), help="unit of the stamps")
    add_monitor_arguments(mo)
    mo.add_argument("--out", required=True)
    mo.set_defaults(func=cmd_monitor)

    pl = sub.add_parser("plan", help="design a calibration motion the robot executes on its own feet")
    pl.add_argument("--urdf", required=True)
    pl.add_argument("--left-foot", required=True, help="left sole link")
    pl.add_argument("--right-foot", required=True, help="right sole link")
    pl.add_argument("--camera", required=True, help="camera link whose poses the odometry gives")
    pl.add_argument("--pelvis", default=None, help="pelvis link (default: where the legs meet)")
    pl.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help="hold joints at a value (e.g. arms, head)")
    pl.add_argument("--out", required=True, help="plan folder: motion.csv, plan.json, plan.png, robot.json")
    pl.add_argument("--duration", type=positive, default=60.0, help="seconds")
    pl.add_argument("--seed", type=count, default=0, help="random seed of the planner's starts (>= 0)")
    plan_defaults = plan_options_defaults()
    pl.add_argument("--stance", type=positive, default=plan_defaults.stance_s,
                    help="about how long the robot stands on one foot [s] (each change of foot costs a transfer and "
                         "two lifts the calibration cannot use)")
    pl.add_argument("--refine", type=count, default=plan_defaults.refine_passes,
                    help="passes re-optimising each phase knowing all the others, after the sequential design "
                         "(0: none, faster)")
    pl.add_argument("--velocity", type=positive, default=plan_defaults.velocity_rad_s,
                    help="joint speed bound [rad/s]; a joint's URDF <limit velocity> where lower")
    pl.add_argument("--acceleration", type=positive, default=plan_defaults.acceleration_rad_s2,
                    help="joint acceleration bound [rad/s^2]")
    pl.add_argument("--limit-margin", type=non_negative, default=plan_defaults.limit_margin_rad,
                    help="distance kept from the joint limits [rad]")
    pl.add_argument("--sole", type=positive, nargs=2, metavar=("LENGTH", "WIDTH"),
                    default=(plan_defaults.feet.length_m, plan_defaults.feet.width_m),
                    help="the sole's rectangle about the foot link's origin [m]")
    pl.add_argument("--balance-margin", type=non_negative, default=plan_defaults.feet.com_margin_m,
                    help="centre of mass and ZMP kept inside the support polygon by [m]")
    pl.add_argument("--camera-rate", type=positive, default=plan_defaults.camera_rate_hz,
                    help="the odometry's rate the design assumes [Hz]")
    pl.add_argument("--rate", type=positive, default=plan_defaults.rate_hz, help="motion.csv rate [Hz] (>= 100)")
    pl.add_argument("--epsilon", type=positive, default=options.DEFAULT_EPSILON_M,
                    help="support threshold the motion keeps (paper eq. 1) [m]")
    pl.set_defaults(func=cmd_plan)
    return p


#: What a failed write says, and what to do about it (results are staged: the previous one is left as it was).
STORAGE_ERRORS = {
    errno.ENOSPC: "the disk is full; free space (or write elsewhere) and run again",
    errno.EDQUOT: "the disk quota is used up; free space (or write elsewhere) and run again",
    errno.EROFS: "the file system is read-only; write elsewhere",
    errno.EACCES: "permission denied; write to a folder you can write",
    errno.EPERM: "not permitted; write to a folder you can write",
}


def storage_error(e: OSError) -> str | None:
    """One line for an operating-system error of writing (full disk, read-only folder), None for others."""
    why = STORAGE_ERRORS.get(e.errno)
    if why is None:
        return None
    where = e.filename or "the output"
    return f"{where}: cannot write: {why} (nothing was replaced: a result is written whole or not at all)"


def _show_warning(message, category, filename, lineno, file=None, line=None):
    if issubclass(category, PoecalWarning):
        print(f"poecal: warning: {render(str(message), FLAGS)}", file=sys.stderr)
    else:
        print(warnings.formatwarning(message, category, filename, lineno, line), end="", file=sys.stderr)


def main(argv=None) -> int:
    if argv is None and len(sys.argv) == 2 and sys.argv[1] in ("--version", "-V"):
        print(f"poecal {__version__}")  # without building the parser (which imports the library)
        return 0
    args = build_parser().parse_args(argv)
    warnings.showwarning = _show_warning
    try:
        return args.func(args)
    except PoecalError as e:
        print(f"poecal: error: {e.render(FLAGS)}", file=sys.stderr)
        return 2
    except OSError as e:
        line = storage_error(e)
        if line is None:
            raise
        print(f"poecal: error: {line}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("poecal: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
