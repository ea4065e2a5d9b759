"""The scripts of ``examples/`` run as a user runs them (from another folder) and print what they promise."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def run_example(name: str, cwd: Path, *args) -> str:
    r = subprocess.run([sys.executable, str(EXAMPLES / name), *map(str, args)], cwd=cwd, capture_output=True,
                       text=True, timeout=900)
    assert r.returncode == 0, r.stderr[-3000:]
    return r.stdout


def test_calibrating_a_walk_improves_a_held_out_walk(tmp_path):
    out = run_example("01_calibrate_a_walk.py", tmp_path, tmp_path / "walk")
    nominal, calibrated = (float(x) for x in re.findall(r"held-out walk, \w+: ([0-9.]+) mm", out))
    assert calibrated < 0.3 * nominal
    assert (tmp_path / "walk" / "calibrated.urdf").is_file()


@pytest.mark.slow
def test_a_planned_motion_is_predicted_to_beat_a_walk(tmp_path):
    out = run_example("02_plan_a_calibration_motion.py", tmp_path, tmp_path / "plan")
    pred = dict(re.findall(r"predicted random-configuration error, (\w+): ([0-9.]+) mm", out))
    assert float(pred["plan"]) < 0.5 * float(pred["walk"]) < 0.5 * float(pred["nominal"])
    assert (tmp_path / "plan" / "motion.csv").is_file() and (tmp_path / "plan" / "plan.json").is_file()


def test_the_monitor_names_the_knocked_joint(tmp_path):
    out = run_example("03_monitor_a_walk.py", tmp_path)
    m = re.search(r"alarm at t = ([0-9.]+) s: changed (.*)", out)
    assert m and 20.0 <= float(m.group(1)) < 30.0 and "R_AnklePitch" in m.group(2), out


def test_a_tracker_calibration_predicts_held_out_postures_better(tmp_path):
    out = run_example("04_calibrate_a_tracker.py", tmp_path)
    nominal, calibrated = (float(x) for x in re.search(r"nominal ([0-9.]+) mm -> calibrated ([0-9.]+) mm",
                                                         out).groups())
    assert calibrated < 0.85 * nominal
