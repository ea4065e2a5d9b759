"""The shipped real TIAGo file as two sessions: rows 1-17 calibrate (``calibrate-tracker``, defaults), rows 18-34
validate (``poecal validate``), once as recorded and once as seen by a tracker moved by 7 mm and 5.2 mrad (a
rigid transform of the second half's points). Prints, for both, the mean errors of the nominal and calibrated
chains with each chain's tracker frame and marker fitted again on the second session (the default) and with the
training's, the verdicts, and how far the re-fitted tracker frame sits from the training's.

    python studies/tracker_sessions.py
"""

from __future__ import annotations

import tempfile
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

from poecal import datasets
from poecal.errors import PoecalWarning
from poecal.estimation import tracker_fit
from poecal.geometry import lie
from poecal.jobs import tracker, validate

TIAGO = datasets.root() / "tiago_qualisys"
#: The second session's tracker: (wx, wy, wz, vx, vy, vz) of its move, rad and m.
MOVE = [0.0, 0.0052, 0.0, 0.005, 0.004, -0.003]


def main() -> None:
    warnings.simplefilter("ignore", PoecalWarning)
    df = pd.read_csv(TIAGO / "qualysis_base_hand_calibration.csv")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        df.iloc[:17].to_csv(tmp / "first.csv", index=False)
        df.iloc[17:].to_csv(tmp / "second.csv", index=False)
        Di = np.linalg.inv(np.asarray(lie.exp(MOVE)))
        moved = df.iloc[17:].copy()
        for k in range(1, 5):
            cols = [f"{a}{k}" for a in "xyz"]
            if cols[0] in moved:
                moved[cols] = moved[cols].to_numpy() @ Di[:3, :3].T + Di[:3, 3]
        moved.to_csv(tmp / "moved.csv", index=False)
        inputs = tracker_fit.TrackerInputs(TIAGO / "tiago_48_schunk.urdf", "base_footprint", "wrist_ft_tool_link",
                                           tmp / "first.csv")
        tracker.run(inputs, tracker_fit.TRACKER_SETTINGS, tmp / "res", report=False)
        print("second session        frames           nominal  calibrated  verdict")
        for name in ("second", "moved"):
            v = validate.run(tmp / "res", tmp / f"{name}.csv", out=tmp / f"v_{name}")
            label = "as recorded" if name == "second" else "tracker moved"
            for frames, part in (("re-registered", v), ("training's", v["training_frames"])):
                e = part["err_pos_mm"]
                print(f"{label:21s} {frames:15s} {e['nominal']['mean']:8.3f}  {e['calibrated']['mean']:10.3f}  "
                      f"{part['verdict']['kind']}")
            m = v["tracker_moved"]["calibrated"]
            print(f"{'':21s} re-fitted frame {m['trans_mm']:.1f} mm / {m['rot_mrad']:.1f} mrad from the training's")


if __name__ == "__main__":
    main()
