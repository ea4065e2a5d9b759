"""``poecal plan``: a calibration motion the robot executes on its own feet."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from ..jobs import plan
from ..planning.options import PlanOptions
from ..walking.motion import Feet
from . import common

__all__ = ["register", "plan_options", "run"]



def register(parser) -> None:
    d = PlanOptions()
    common.add_robot_arguments(parser, "hold joints at a value (e.g. arms, head)")
    parser.add_argument("--out", required=True, help="plan folder: motion.csv, plan.json, plan.png, robot.json")
    parser.add_argument("--duration", type=common.positive, default=d.duration_s, help="seconds")
    parser.add_argument("--seed", type=common.count, default=d.seed, help="random seed of the planner's starts (>= 0)")
    parser.add_argument("--stance", type=common.positive, default=d.stance_s,
                        help="about how long the robot stands on one foot [s] (each change of foot costs a transfer "
                             "and two lifts the calibration cannot use)")
    parser.add_argument("--refine", type=common.count, default=d.refine_passes,
                        help="passes re-optimising each phase knowing all the others, after the sequential design "
                             "(0: none, faster)")
    parser.add_argument("--velocity", type=common.positive, default=d.velocity_rad_s,
                        help="joint speed bound [rad/s]; a joint's URDF <limit velocity> where lower")
    parser.add_argument("--acceleration", type=common.positive, default=d.acceleration_rad_s2,
                        help="joint acceleration bound [rad/s^2]")
    parser.add_argument("--limit-margin", type=common.non_negative, default=d.limit_margin_rad,
                        help="distance kept from the joint limits [rad]")
    parser.add_argument("--effort-share", type=common.positive, default=d.effort_share,
                        help="each joint's torque kept within this share of its URDF <limit effort> (the rest is "
                             "the balance controller's)")
    parser.add_argument("--sole", type=common.positive, nargs=2, metavar=("LENGTH", "WIDTH"),
                        default=(d.feet.length_m, d.feet.width_m),
                        help="the sole's rectangle about the foot link's origin [m]")
    parser.add_argument("--balance-margin", type=common.non_negative, default=d.feet.com_margin_m,
                        help="centre of mass and ZMP kept inside the support polygon by [m]")
    parser.add_argument("--clearance", type=common.non_negative, default=d.clearance_m,
                        help="the swing sole's corners kept this far above the support sole's ground plane in "
                             "excitation [m]")
    parser.add_argument("--swing-height", type=common.positive, default=d.swing_height,
                        help="the swing sole kept at most this share of the straight-leg height over the support "
                             "sole's plane")
    parser.add_argument("--camera-rate", type=common.positive, default=d.camera_rate_hz,
                        help="the odometry's rate the design assumes [Hz]")
    parser.add_argument("--rate", type=common.positive, default=d.rate_hz, help="motion.csv rate [Hz] (>= 100)")
    parser.add_argument("--workers", type=int, default=None,
                        help="processes finding the two feet's phases at once (default: 2 where there are 2 cores; "
                             "the plan is the same with 1)")
    parser.add_argument("--epsilon", type=common.positive, default=d.epsilon_m,
                        help="support threshold the motion keeps (paper eq. 1) [m]")


def plan_options(args) -> PlanOptions:
    return replace(PlanOptions(), duration_s=args.duration, seed=args.seed, velocity_rad_s=args.velocity,
                   acceleration_rad_s2=args.acceleration, limit_margin_rad=args.limit_margin,
                   feet=Feet(args.sole[0], args.sole[1], args.balance_margin), camera_rate_hz=args.camera_rate,
                   rate_hz=args.rate, epsilon_m=args.epsilon, stance_s=args.stance, refine_passes=args.refine,
                   swing_height=args.swing_height, effort_share=args.effort_share,
                   clearance_m=args.clearance)


def run(args) -> int:
    spec = common.robot_spec(args)
    opts = plan_options(args)
    summ = plan.run(spec, opts, args.out, progress=common.say, workers=args.workers)
    pred = summ["predicted"]
    print(f"wrote {args.out}: motion.csv ({summ['duration_s']:.1f} s at {summ['rate_hz']:g} Hz), plan.json, plan.png")
    print("predicted random-configuration error (RMS; of motion.csv as a calibration will pair it, on fresh random "
          "configurations: not the planner's running estimate above): nominal {:.2f} mm, a walk of the same duration "
          "{:.2f} mm ({} directions determined), the plan {:.2f} mm ({} directions)".format(
              pred["nominal"]["random_rms_mm"], pred["walk"]["random_rms_mm"], pred["walk"]["determined"],
              pred["plan"]["random_rms_mm"], pred["plan"]["determined"]))
    print(f"simulate it: poecal simulate --robot {args.out} --motion {Path(args.out) / 'motion.csv'} --actual random "
          "--out SIM")
    return 0
