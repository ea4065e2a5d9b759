"""The command line end to end: ``poecal calibrate`` and its result folder, one-line errors."""

import json

import numpy as np
import pandas as pd
import pytest
from helpers import DYROS_DIR, run_cli

from poecal.geometry import urdf

DYROS = DYROS_DIR / "nominal.urdf"


def calibrate_args(walk, out, *extra):
    return ("calibrate", "--urdf", walk / "nominal.urdf", "--joints", walk / "joints.csv", "--poses",
            walk / "camera.tum", "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera",
            "--out", out, *extra)


def test_calibrate_command_writes_the_contracted_files(walk_files, tmp_path):
    out = tmp_path / "result"
    r = run_cli(*calibrate_args(walk_files, out, "--noise-std", "0.115mm,0.058mrad"))
    assert r.returncode == 0, r.stderr
    assert "determined " in r.stdout and "prior            chosen by the data" in r.stdout and "rms error" in r.stdout
    assert r.stderr.count("  gn: ") == 1  # one solve, one line
    params = pd.read_parquet(out / "parameters.parquet")
    assert list(params.columns) == ["name", "joint", "component", "unit", "nominal", "calibrated", "std",
                                    "identifiable"]
    assert len(params) == 90 and params.identifiable.dtype == bool
    pairs_df = pd.read_parquet(out / "pairs.parquet")
    assert {"err_pos_mm_nominal", "err_pos_mm_calibrated", "err_rot_mrad_nominal", "err_rot_mrad_calibrated",
            "robust_weight", "foot", "t_a_s"} <= set(pairs_df.columns)
    hist = pd.read_parquet(out / "history.parquet")
    assert {"iteration", "cost", "step_norm_m_equivalent", "mean_err_pos_mm", "mean_err_rot_mrad"} <= set(hist.columns)
    summary = json.loads((out / "summary.json").read_text())
    for key in ("pairs", "rank", "condition_number", "unidentifiable_directions", "rms_err_pos_mm_before",
                "rms_err_pos_mm_after", "solver_status", "wall_time_s", "estimator"):
        assert key in summary
    assert summary["rms_err_pos_mm_after"] <= summary["rms_err_pos_mm_before"]
    est = summary["estimator"]  # what the data decided (rank) and what the prior decided
    assert est["kind"] == "evidence" and 1e-3 < est["prior_std"]["metre_equivalent"] < 2e-2
    assert summary["rank"] + summary["unidentifiable_weak"] + summary["unidentifiable_structural"] == 90
    assert summary["unidentifiable_structural"] == 42 and np.isfinite(params["std"]).all()
    r = run_cli(*calibrate_args(walk_files, tmp_path / "t", "--max-std", "3"))  # truncation, as before
    assert r.returncode == 0, r.stderr
    assert "identified       " in r.stdout and "(std at most 3 mm" in r.stdout
    t = json.loads((tmp_path / "t" / "summary.json").read_text())
    assert t["estimator"]["kind"] == "truncate" and t["rank"] < summary["rank"] + summary["unidentifiable_weak"]
    # calibrated.urdf carries the calibrated parameters
    model = urdf.build_model(urdf.load(out / "calibrated.urdf"), {"left": ("L_Sole", "Camera"),
                                                                   "right": ("R_Sole", "Camera")})
    np.testing.assert_allclose(model.nominal, params.calibrated.to_numpy(), atol=1e-12)


def test_calibrate_command_options(walk_files, tmp_path):
    r = run_cli(*calibrate_args(walk_files, tmp_path / "a", "--solver", "ipopt", "--bounds", "10mm,20mrad",
                                "--prior", "5mm,10mrad", "--loss", "huber", "--pairs", "span"))
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert s["solver"] == "ipopt" and s["settings"]["loss"] == "huber" and s["data"]["strategy"] == "span"
    assert s["settings"]["bounds"] == [0.01, 0.02]
    assert "note: span pairs of frame-to-frame odometry share increments" in r.stderr  # a mismatch is named
    r = run_cli(*calibrate_args(walk_files, tmp_path / "c", "--clock-offset", "auto"))
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "c" / "summary.json").read_text())
    clock = s["clock_offset"]  # this walk's camera has no lag
    assert clock["estimated"] and abs(clock["offset_s"]) < max(3 * clock["std_s"], 1e-4) and "clock offset" in r.stdout
    assert (tmp_path / "c" / "clock_offset.parquet").exists()
    r = run_cli("report", tmp_path / "c")
    assert r.returncode == 0, r.stderr
    svg = (tmp_path / "c" / "clock_offset.svg").read_text()  # both panels, each with its estimate's band
    assert svg.count("clip-path=") == 2 and svg.count('fill-opacity="0.25"') >= 2
    assert "<h2>Clock offset</h2>" in (tmp_path / "c" / "report.html").read_text()
    r = run_cli(*calibrate_args(walk_files, tmp_path / "b", "--pairs", "anchored", "--odometry", "pose"))
    assert r.returncode == 0, r.stderr
    s = json.loads((tmp_path / "b" / "summary.json").read_text())
    pairs_df = pd.read_parquet(tmp_path / "b" / "pairs.parquet")
    # one row per frame used: each phase's frames against its first
    assert s["data"]["strategy"] == "anchored" and len(pairs_df) == s["data"]["frames_used"]
    assert (pairs_df.groupby("phase").frame_a.nunique() == 1).all()
    moved = pairs_df[pairs_df.frame_a != pairs_df.frame_b]  # the rms leaves out each phase's self-pair
    assert s["rms_err_pos_mm_after"] == pytest.approx(np.sqrt(np.mean(moved.err_pos_mm_calibrated ** 2)))


@pytest.mark.parametrize("extra,match", [
    (("--left-foot", "L_sole"), "unknown link 'L_sole'; closest names: L_Sole"),
    (("--epsilon", "0.5"), "only 0 single-support pair"),
    (("--bounds", "10mm"), "give a positive finite length and angle"),
    (("--noise-std", "nanmm,0.1mrad"), "give a positive finite length and angle"),
    (("--noise-std", "infmm,0.1mrad"), "give a positive finite length and angle"),
    (("--bandwidth", "nan"), "'nan' is not a finite number"),
    (("--epsilon", "-0.05"), "'-0.05' must be positive"),
    (("--bounds", "10mm,20mrad"), "bounds need --solver ipopt"),
    (("--clock-offset", "100"), "do not overlap the joint log"),
    (("--pairs", "anchored"), "set --odometry pose"),
    (("--clock-offset", "soon"), "give the camera clock's lag in seconds"),
    (("--clock-offset", "auto", "--clock-offset-search", "0"), "--clock-offset-search: '0' must be positive"),
])
def test_calibrate_command_errors_are_one_line(walk_files, tmp_path, extra, match):
    args = list(calibrate_args(walk_files, tmp_path / "bad"))
    if extra[0] == "--left-foot":
        args[args.index("--left-foot") + 1] = extra[1]
    else:
        args += list(extra)
    r = run_cli(*args)
    assert r.returncode == 2 and match in r.stderr and "Traceback" not in r.stderr
    assert len([line for line in r.stderr.splitlines() if "error" in line]) == 1
    assert not (tmp_path / "bad" / "calibrated.urdf").exists()


def test_failed_fit_writes_no_calibrated_urdf(walk_files, tmp_path):
    """Joints that never move identify nothing: a one-line error and no result files."""
    joints = pd.read_csv(walk_files / "joints.csv")
    still = joints.copy()
    for c in still.columns[1:]:
        still[c] = joints[c].iloc[0]
    still["R_KneePitch"] = -1.2  # the right foot is lifted: the left carries the whole time
    still["R_HipPitch"] = 0.6
    still.to_csv(tmp_path / "still.csv", index=False)
    lines = (walk_files / "camera.tum").read_text().splitlines()
    first = next(line for line in lines if not line.startswith("#")).split()
    static = [" ".join([line.split()[0]] + first[1:]) for line in lines if not line.startswith("#")]
    (tmp_path / "static.tum").write_text("\n".join(static) + "\n")
    out = tmp_path / "out"
    r = run_cli("calibrate", "--urdf", walk_files / "nominal.urdf", "--joints", tmp_path / "still.csv", "--poses",
                tmp_path / "static.tum", "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera",
                "--out", out)
    assert r.returncode == 2 and "rank 0" in r.stderr and "Traceback" not in r.stderr
    assert not (out / "calibrated.urdf").exists() and not (out / "parameters.parquet").exists()


def test_chain_command_prints_the_chain():
    r = run_cli("chain", "--urdf", str(DYROS), "--from", "L_Sole", "--to", "Camera")
    assert r.returncode == 0, r.stderr
    assert "6 joints, 48 parameters" in r.stdout
    assert "block camera_mount" in r.stdout and "[ 0.       0.       0.524" in r.stdout


def test_bad_input_is_one_line_without_traceback(tmp_path):
    r = run_cli("chain", "--urdf", str(DYROS), "--from", "L_sole", "--to", "Camera")
    assert r.returncode == 2
    assert r.stderr.strip().count("\n") == 0 and "Traceback" not in r.stderr
    assert "unknown link 'L_sole'; closest names: L_Sole" in r.stderr
    bad = tmp_path / "b.urdf"
    bad.write_text("<robot><link name='a'>")
    r = run_cli("chain", "--urdf", str(bad), "--from", "a", "--to", "b")
    assert r.returncode == 2 and "malformed XML" in r.stderr and "Traceback" not in r.stderr
    r = run_cli("chain", "--urdf", str(DYROS), "--from", "L_Sole", "--to", "Camera", "--freeze", "L_KneePitch")
    assert r.returncode == 2 and "expected JOINT=VALUE" in r.stderr


def test_every_command_default_is_the_library_default():
    """``poecal X`` with only its required arguments builds exactly the library's default options, so that the
    library called with its defaults does what the command does (and a changed default has one owner)."""
    import inspect
    from pathlib import Path

    from poecal import simulate as sim_mod
    from poecal.cli import build_parser, common
    from poecal.cli import calibrate as cli_calibrate
    from poecal.cli import plan as cli_plan
    from poecal.cli import simulate as cli_simulate
    from poecal.cli import tracker as cli_tracker
    from poecal.estimation import clock
    from poecal.estimation.monitoring import MonitorOptions
    from poecal.estimation.pipeline import Inputs
    from poecal.estimation.tracker_fit import TRACKER_SETTINGS, TrackerInputs
    from poecal.geometry.robot import RobotSpec
    from poecal.jobs import demo, deploy, simulation
    from poecal.options import PairOptions, Settings
    from poecal.planning.options import PlanOptions

    parse = build_parser().parse_args
    robot = ["--urdf", "u.urdf", "--left-foot", "L", "--right-foot", "R", "--camera", "C"]
    a = parse(["calibrate", *robot, "--joints", "j.csv", "--poses", "p.tum", "--out", "o"])
    assert cli_calibrate.pair_options(a) == PairOptions()
    assert common.settings(a, Settings()) == Settings()
    assert a.clock_offset_search == clock.DEFAULT_SEARCH_S
    assert cli_calibrate.inputs(a) == Inputs(RobotSpec(Path("u.urdf"), "L", "R", "C"), Path("j.csv"), Path("p.tum"))
    t = parse(["calibrate-tracker", "--urdf", "u.urdf", "--base", "b", "--tool", "t", "--measurements", "m.csv",
               "--out", "o"])
    assert common.settings(t, TRACKER_SETTINGS) == TRACKER_SETTINGS and TRACKER_SETTINGS.loss == "huber"
    assert t.noise_std == "0.5mm,1mrad"
    assert cli_tracker.inputs(t) == TrackerInputs(Path("u.urdf"), "b", "t", Path("m.csv"))
    s = parse(["simulate", "--robot", "dyros_jet", "--out", "o"])
    assert cli_simulate.gait(s) == sim_mod.Gait() and cli_simulate.noise(s) == sim_mod.Noise.preset("paper")
    assert (s.seed, s.actual, s.epsilon) == (simulation.DEFAULT_SEED, simulation.ACTUAL[0], PairOptions().epsilon_m)
    assert simulation.BagFormat(s.bag_storage, s.pose_type, s.stamp_start) == simulation.BagFormat()
    p = parse(["plan", *robot, "--out", "o"])
    assert cli_plan.plan_options(p) == PlanOptions()
    for cmd in (["monitor", "--result", "r", "--joints", "j", "--poses", "p", "--out", "o"],
                ["codegen", "--result", "r", "--out", "o"]):
        assert common.monitor_options(parse(cmd)) == MonitorOptions()
    g = parse(["codegen", "--result", "r", "--out", "o"])
    assert g.prefix == inspect.signature(deploy.generate_for_result).parameters["prefix"].default
    d = parse(["demo"])
    defaults = {k: v.default for k, v in inspect.signature(demo.run).parameters.items()}
    assert (d.out, d.duration, d.seed, d.solver) == (defaults["out"], defaults["duration_s"], defaults["seed"],
                                                      defaults["solver"])


def test_the_command_line_loads_only_the_chosen_command(tmp_path):
    """``poecal --help`` lists every command without the numerical libraries; a command loads its own module."""
    import subprocess
    import sys

    code = ("import sys; from poecal.cli import main; main(['--help'])")
    r = subprocess.run([sys.executable, "-c", code + "\n"], capture_output=True, text=True)
    assert r.returncode == 0 and "calibrate-tracker" in r.stdout and "monitor" in r.stdout
    probe = ("import sys\nfrom poecal.cli import build_parser\nbuild_parser([]).parse_known_args(['chain'])\n"
             "print('numpy' in sys.modules, 'casadi' in sys.modules)")
    r = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True)
    assert r.stdout.split() == ["False", "False"], r.stderr
    r = run_cli("chain", "--urdf", DYROS, "--from", "L_Sole", "--to", "Camera")
    assert r.returncode == 0 and "joints" in r.stdout, r.stderr


def test_every_option_has_help_and_the_help_shows_the_defaults():
    """Each command's options say what they are, and the help names the defaults (not None or False)."""
    import argparse

    from poecal.cli import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for name, parser in sub.choices.items():
        for action in parser._actions:
            if action.option_strings and action.option_strings[0] != "-h":
                assert action.help, (name, action.option_strings)
    text = sub.choices["simulate"].format_help()
    assert "(default: circle)" in text and "(default: None)" not in text and "talos" in text
