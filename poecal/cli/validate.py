"""``poecal validate``: a result's predictions on new data (tracker postures, or a new walk)."""

from __future__ import annotations

from pathlib import Path

from .. import options
from ..errors import PoecalError
from ..estimation.pipeline import WalkSource
from ..jobs import validate
from . import common

__all__ = ["register", "run"]



def register(parser) -> None:
    parser.add_argument("--result", required=True, help="a folder written by calibrate, calibrate-tracker or demo")
    parser.add_argument("--measurements", default=None, help="tracker result: new postures (the M.csv format)")
    common.add_walk_arguments(parser)
    parser.add_argument("--time-unit", default=WalkSource.__dataclass_fields__["time_unit"].default,
                        choices=list(options.TIME_UNITS), help="walk: unit of the stamps")
    parser.add_argument("--out", default=None,
                        help="folder for the validation (validation.parquet, validation.json); default: "
                             "validation.parquet inside the result folder (give --out for a read-only result)")


def run(args) -> int:
    walk = None
    if args.joints or args.poses or args.bag:
        if args.measurements:
            raise PoecalError("give --measurements (a tracker result) or a walk (a walking result), not both")
        joints, poses, bag = common.walk_source(args)
        walk = WalkSource(joints, poses, bag, args.time_unit)
    elif not args.measurements:
        raise PoecalError("give what to validate on: --measurements M.csv (a tracker result), or --joints J "
                          "--poses P or --bag B (a walking result)")
    out = validate.run(args.result, Path(args.measurements) if args.measurements else None, walk, progress=common.say,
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
    if out.get("verdict"):
        from ..estimation.evaluate import Verdict

        units = "postures" if out["kind"] == "tracker" else "phases"
        print(f"verdict          {Verdict(**out['verdict']).describe(units)}")
    if out.get("note"):
        print(f"note             {out['note']}")
    print(f"wrote            {out['table']}")
    return 0
