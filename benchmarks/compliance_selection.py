"""Cost of ``calibrate-tracker --compliance auto`` against the default command, in the same run, on the shipped
real TIAGo file: whole processes (imports and the result folder included, median of 3), and the selection alone
against the exhaustive forward selection it replaces (every candidate set cross-validated in full), with the
joints and held-out errors each keeps.

Run by hand: ``python benchmarks/compliance_selection.py [--repeats 3]``. Prints a table; asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

from poecal import datasets  # noqa: E402
from poecal.errors import PoecalWarning  # noqa: E402
from poecal.estimation import tracker_fit  # noqa: E402

TIAGO = datasets.root() / "tiago_qualisys"
ARGS = ["--urdf", str(TIAGO / "tiago_48_schunk.urdf"), "--base", "base_footprint", "--tool", "wrist_ft_tool_link",
        "--measurements", str(TIAGO / "qualysis_base_hand_calibration.csv")]


def command_s(mode: str, out: Path) -> float:
    t0 = time.perf_counter()
    subprocess.run([sys.executable, "-m", "poecal.cli", "calibrate-tracker", *ARGS, "--compliance", mode, "--out",
                    str(out)], check=True, capture_output=True)
    return time.perf_counter() - t0


def exhaustive(setup, settings, folds):
    """Greedy forward selection cross-validating every candidate set in full: (joints, held-out mm, sets)."""
    def score(joints):
        return float(tracker_fit.cross_validate(setup, settings, joints, folds=folds)["heldout_mm_calibrated"].mean())

    chosen, current, candidates, sets = (), score(()), list(tracker_fit.loaded_joints(setup)), 1
    while candidates:
        trials = {j: score(chosen + (j,)) for j in candidates}
        sets += len(trials)
        best = min(trials, key=trials.get)
        if trials[best] >= (1 - tracker_fit.MIN_GAIN) * current:
            break
        chosen, current = chosen + (best,), trials[best]
        candidates.remove(best)
    return chosen, current, sets


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args()
    warnings.simplefilter("ignore", PoecalWarning)
    with tempfile.TemporaryDirectory() as tmp:
        command_s("off", Path(tmp) / "warm")  # the kernel compiled and cached before timing
        off = statistics.median(command_s("off", Path(tmp) / f"off{k}") for k in range(args.repeats))
        auto = statistics.median(command_s("auto", Path(tmp) / f"auto{k}") for k in range(args.repeats))
    inputs = tracker_fit.TrackerInputs(TIAGO / "tiago_48_schunk.urdf", "base_footprint", "wrist_ft_tool_link",
                                       TIAGO / "qualysis_base_hand_calibration.csv", compliance="auto")
    setup = tracker_fit.load(inputs)
    settings = tracker_fit.TRACKER_SETTINGS
    folds = tracker_fit.Folds.make(setup, settings)
    t0 = time.perf_counter()
    choice = tracker_fit.choose_compliance(setup, settings, folds=folds)
    t_screened = time.perf_counter() - t0
    t0 = time.perf_counter()
    joints, error, sets = exhaustive(setup, settings, folds)
    t_full = time.perf_counter() - t0
    print(f"calibrate-tracker on {TIAGO.name} ({setup.measurements.count} postures), median of {args.repeats}:")
    print(f"  --compliance off   {off:6.2f} s")
    print(f"  --compliance auto  {auto:6.2f} s   {auto / off:.2f}x the default")
    print("selection alone:")
    print(f"  screened    {t_screened:6.2f} s  {len(choice.cross_validated_mm)} sets in full  "
          f"{', '.join(choice.joints) or 'none'}  {choice.cv['heldout_mm_calibrated'].mean():.4f} mm")
    print(f"  exhaustive  {t_full:6.2f} s  {sets} sets in full  {', '.join(joints) or 'none'}  {error:.4f} mm"
          f"   ({t_full / t_screened:.1f}x the screened)")


if __name__ == "__main__":
    main()
