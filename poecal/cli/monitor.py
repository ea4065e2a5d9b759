"""``poecal monitor``: replay a walk against a result: change detection and re-estimation per support phase."""

from __future__ import annotations

import sys

from .. import options
from ..estimation.pipeline import WalkSource
from ..jobs import monitor
from . import common

__all__ = ["register", "run"]



def register(parser) -> None:
    parser.add_argument("--result", required=True, help="folder written by poecal calibrate or poecal demo")
    common.add_walk_arguments(parser)
    parser.add_argument("--time-unit", default=WalkSource.__dataclass_fields__["time_unit"].default,
                        choices=list(options.TIME_UNITS), help="unit of the stamps")
    common.add_monitor_arguments(parser)
    parser.add_argument("--out", required=True, help="folder for the monitor's tables and figure")


def run(args) -> int:
    joints, poses, bag = common.walk_source(args)
    opts = common.monitor_options(args)
    summ = monitor.run(args.result, WalkSource(joints, poses, bag, args.time_unit), args.out, opts,
                       progress=common.say)
    print(f"phases           {summ.phases} single-support phases, {summ.per_phase_ms:.1f} ms each")
    if summ.alarms:
        for a in summ.alarms:
            print(f"alarm            t = {a.t_s:.1f} s: {a.describe()}")
        if summ.refused:
            print(f"poecal: warning: {summ.refused}", file=sys.stderr)
            print(f"wrote            {args.out}/recalibrated.urdf (the result's model: the re-estimate was refused), "
                  "monitor.parquet")
        else:
            print(f"wrote            {args.out}/recalibrated.urdf (re-estimated after the last alarm), monitor.parquet")
    else:
        print(f"no change        the walk agrees with the result; {args.out}/recalibrated.urdf is its model")
    return 0
