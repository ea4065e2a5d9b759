"""``poecal demo``: the paper's experiment end to end on the shipped DYROS-JET model."""

from __future__ import annotations

import inspect

from .. import options
from ..jobs import demo
from . import common

__all__ = ["register", "run"]



def register(parser) -> None:
    defaults = {k: v.default for k, v in inspect.signature(demo.run).parameters.items()}
    parser.add_argument("--out", default=defaults["out"], help=f"result folder (default: ./{defaults['out']})")
    parser.add_argument("--duration", type=common.positive, default=defaults["duration_s"], help="walk duration [s]")
    parser.add_argument("--seed", type=common.count, default=defaults["seed"],
                        help="the simulation's random seed (a whole number >= 0)")
    parser.add_argument("--solver", default=defaults["solver"], choices=options.SOLVERS,
                        help=common.SOLVER_HELP)
    parser.add_argument("--plan", action="store_true",
                        help="also plan a calibration motion of the same duration and calibrate from it (side by side)")


def run(args) -> int:
    summ = demo.run(args.out, duration_s=args.duration, seed=args.seed, solver=args.solver, progress=common.say,
                    plan=args.plan)
    common.print_summary(summ, args.out)
    if args.plan:
        print(f"{'relative position error':26s} {'nominal':>10s} {'from the walk':>14s} {'from the plan':>14s}")
        for k, v in summ.extra["evaluation"].items():
            plan_mm = f"{v['calibrated_from_plan_mm']:8.3f} mm" if "calibrated_from_plan_mm" in v else ""
            print(f"  {k:24s} {v['nominal_mm']:8.3f} mm {v['calibrated_mm']:11.3f} mm {plan_mm:>14s}")
        print(f"plan             {args.out}/plan/ (motion.csv, plan.json, plan.png)")
    else:
        print(f"{'relative position error':26s} {'nominal':>10s} {'calibrated':>11s}")
        for k, v in summ.extra["evaluation"].items():
            print(f"  {k:24s} {v['nominal_mm']:8.3f} mm {v['calibrated_mm']:8.3f} mm")
    print(f"report           {args.out}/report.html (total {summ.wall_time_s:.1f} s)")
    return 0
