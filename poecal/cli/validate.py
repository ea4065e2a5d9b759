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
    parser.add_argument("--measurements", default=None,
                        help="tracker result: new postures (the file calibrate-tracker reads: joint columns and "
                             "marker points x1,y1,z1 ... or a pose x,y,z,qx,qy,qz,qw)")
    parser.add_argument("--same-tracker", action="store_true",
                        help="tracker result: the tracker has not moved since the training postures (the same "
                             "session); keep the training's tracker frame and marker. Default: fit them again on "
                             "the new postures, so that the errors are the arm's, not the tracker's re-setup")
    common.add_walk_arguments(parser)
    parser.add_argument("--time-unit", default=WalkSource.__dataclass_fields__["time_unit"].default,
                        choices=list(options.TIME_UNITS), help="walk: unit of the stamps")
    parser.add_argument("--truth", default=None, metavar="SIM_DIR",
                        help="walking result: the poecal simulate folder of the walk; both models are also scored "
                             "against its actual robot (errors free of the odometry's noise)")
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
                       out=args.out, reregister=not args.same_tracker, truth=args.truth)
    what = f"{out['postures']} postures" if out["kind"] == "tracker" else \
        f"{out['pairs']['left'] + out['pairs']['right']} pairs of the {'training' if out.get('note') else 'new'} walk"
    print(f"validated        {what}")
    if out.get("frames") == "re-registered":
        print("frames           each chain's tracker frame and marker fitted again on these postures (the arm's "
              "error); --same-tracker keeps the training's")
    print(f"{'':17s}{'nominal':>24s}   {'calibrated':>24s}")
    rows = [(out, "err_pos_mm", "position [mm]"), (out, "err_rot_mrad", "rotation [mrad]"),
            (out, "pairs_pos_mm", "pairs, tracker-free [mm]")]
    if "training_frames" in out:
        rows.append((out["training_frames"], "err_pos_mm", "training's frames [mm]"))
    if "truth" in out:
        rows += [(out["truth"], "err_pos_mm", "vs truth, position [mm]"),
                 (out["truth"], "err_rot_mrad", "vs truth, rotation [mrad]")]
    for where, key, label in rows:
        if key in where:
            a, b = where[key]["nominal"], where[key]["calibrated"]
            fmt = lambda s: f"{s['mean']:.3f} / {s['rms']:.3f} / {s['max']:.3f}"  # noqa: E731
            print(f"  {label:24s} {fmt(a):>16s}   {fmt(b):>24s}   (mean / rms / max)")
    if "tracker_moved" in out:
        m = out["tracker_moved"]["calibrated"]
        print(f"tracker          moved {m['trans_mm']:.3g} mm, {m['rot_mrad']:.3g} mrad from the training's frame "
              "(re-fitted with the calibrated chain)")
    if out.get("verdict"):
        from ..estimation.evaluate import Verdict

        units = "postures" if out["kind"] == "tracker" else "phases"
        print(f"verdict          {Verdict(**out['verdict']).describe(units)}")
        if "truth" in out:
            print(f"against truth    {Verdict(**out['truth']['verdict']).describe(units)}")
    if out.get("note"):
        print(f"note             {out['note']}")
    print(f"wrote            {out['table']}")
    return 0
