"""``poecal codegen``: C code of a calibration result (kinematics, residuals, the on-board monitor)."""

from __future__ import annotations

import inspect

from ..jobs import deploy
from . import common

__all__ = ["register", "run"]



def register(parser) -> None:
    parser.add_argument("--result", required=True, help="folder written by poecal calibrate or poecal demo")
    parser.add_argument("--out", required=True, help="folder for the C sources")
    parser.add_argument("--prefix", default=inspect.signature(deploy.generate_for_result).parameters["prefix"].default,
                        help="prefix of the C symbols (sanitised)")
    common.add_monitor_arguments(parser, " of the generated monitor (as poecal monitor)")


def run(args) -> int:
    opts = common.monitor_options(args)
    written = deploy.generate_for_result(args.result, args.out, prefix=args.prefix, monitor=opts,
                                          progress=common.say)
    print(f"wrote {len(written)} files to {args.out}: " + ", ".join(p.name for p in written))
    print(f"build: make -C {args.out} && {args.out}/example")
    header = next((p for p in written if p.name.endswith("_monitor.h")), None)
    if header is not None:
        print(f"monitor: {header} (init/update/solve); replay a walk: make -C {args.out} && "
              f"{args.out}/monitor_replay < PAIRS.txt (its format: the top of monitor_replay.c)")
    return 0
