"""Calibrate an arm from a tracker: the real TIAGo arm and its 34 Qualisys postures shipped with poecal, with
the tracker frame and the marker body fitted along, and cross-validated over the postures.

Run from anywhere: ``python examples/04_calibrate_a_tracker.py``.
"""

import poecal
from poecal import datasets
from poecal.estimation.tracker_fit import TRACKER_SETTINGS

# 1. The chain base -> tool and the measurements (a column per joint, the marker's pose in the tracker frame).
folder = datasets.path("tiago_qualisys")
inputs = poecal.TrackerInputs(folder / "tiago_48_schunk.urdf", "base_footprint", "wrist_ft_tool_link",
                              folder / "qualysis_base_hand_calibration.csv")

# 2. The fit and a 5-fold cross-validation (each fold calibrated again on the others).
calibration = poecal.calibrate_tracker(inputs, TRACKER_SETTINGS, progress=print)

# 3. What cross-validation says: postures the fit did not see, nominal chain against calibrated.
cv = calibration.cross_validation
print(f"held-out postures: nominal {cv['heldout_mm_nominal'].mean():.2f} mm -> calibrated "
      f"{cv['heldout_mm_calibrated'].mean():.2f} mm")
