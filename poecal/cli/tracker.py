"""``poecal calibrate-tracker``: a fixed-base chain from a tracker's measurements of a marker on its tool."""

from __future__ import annotations

from pathlib import Path

from ..estimation.tracker_fit import COMPLIANCE, TRACKER_SETTINGS, TrackerInputs
from ..jobs import tracker
from ..outputs.summary import FitSummary
from . import common

__all__ = ["register", "inputs", "run"]



def register(parser) -> None:
    defaults = TrackerInputs.__dataclass_fields__
    parser.add_argument("--urdf", required=True, help="the robot's URDF")
    parser.add_argument("--base", required=True, help="the chain's base link (the tracker frame is fitted in it)")
    parser.add_argument("--tool", required=True, help="the link that carries the marker (its offset is fitted)")
    parser.add_argument("--measurements", required=True,
                        help="CSV or Parquet, one row per posture: a column per chain joint and marker points "
                             "x1,y1,z1[,x2,...] or a pose x,y,z,qx,qy,qz,qw (metres, tracker frame)")
    parser.add_argument("--out", required=True, help="result folder (replaced as a whole when the run succeeds)")
    common.add_solver_arguments(parser, TRACKER_SETTINGS,
                                "tracker noise std per coordinate (and per rotation component, poses)", "5mm,10mrad",
                                "huber by default: real postures include a few that disagree with the rest")
    parser.add_argument("--freeze", nargs="*", metavar="JOINT=VALUE", help="joints held at a value")
    parser.add_argument("--compliance", default=defaults["compliance"].default, choices=COMPLIANCE,
                        help="joint compliance under gravity (URDF inertials): off, on (every loaded joint), or auto "
                             "(the joints cross-validation keeps; slower)")
    parser.add_argument("--gravity", nargs=3, type=common.number, default=defaults["gravity"].default,
                        metavar=("X", "Y", "Z"), help="gravity's direction in the base link")
    parser.add_argument("--folds", type=int, default=defaults["folds"].default,
                        help="cross-validation folds over the postures")
    parser.add_argument("--no-report", action="store_true", help="skip report.html and its figures")
    parser.add_argument("--accept-misfit", action="store_true",
                        help="write the result even when the nominal chain is centimetres off (with a warning)")


def inputs(args) -> TrackerInputs:
    return TrackerInputs(Path(args.urdf), args.base, args.tool, Path(args.measurements),
                         common.parse_freeze(args.freeze), compliance=args.compliance, gravity=tuple(args.gravity),
                         folds=args.folds)


def run(args) -> int:
    summ = tracker.run(inputs(args), common.settings(args, TRACKER_SETTINGS), args.out, progress=common.say,
                       report=not args.no_report, accept_misfit=args.accept_misfit)
    cv = summ["cross_validation"]
    print(f"postures         {summ['postures']}, {summ['measured']} measured")
    for line in common.directions_lines(FitSummary.from_json(summ), "tracker"):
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
          f"(the whole job {summ['wall_time_s']:.1f} s, after start-up)")
    return 0
