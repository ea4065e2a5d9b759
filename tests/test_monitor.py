"""poecal monitor: a walk replayed against a calibration, one support phase at a time: the test's statistic is
chi-square without a change (no alarm on a long walk), a knock is detected within a few phases and its joint
named, and the re-estimated URDF predicts the changed robot better than the calibration it started from."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest
from helpers import one_line_error, run_cli

from poecal import datasets, evaluate
from poecal import simulate as S
from poecal.jobs import simulation
from poecal.robot import Robot, RobotSpec

same_worker = pytest.mark.xdist_group("monitor")
CHANGE = {"R_AnklePitch.wz": 0.02}  # a knock: 20 mrad on one joint origin
CHANGE_AT_S = 40.0
NOISE_STD = "0.11547mm,0.057735mrad"  # the paper's uniform noise as std


def write_walk(sim, folder):
    S.write(sim, folder)
    return folder / "joints.csv", folder / "camera.tum"


@pytest.fixture(scope="module")
def calibrated(tmp_path_factory):
    """DYROS-JET deformed at random (seed 1), calibrated by ``poecal calibrate`` from a 60 s walk."""
    root = tmp_path_factory.mktemp("monitor")
    robot = Robot.load(datasets.robot_spec("dyros_jet"))
    actual = S.random_actual(robot.model, 1)
    joints, poses = write_walk(S.simulate(robot, S.Gait(duration_s=60), S.Noise.preset("paper"), seed=1,
                                          actual=actual), root / "train")
    r = run_cli("calibrate", "--urdf", root / "train" / "nominal.urdf", "--joints", joints, "--poses", poses,
                "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera", "--pelvis", "base_link",
                "--noise-std", NOISE_STD, "--no-report", "--out", root / "cal")
    assert r.returncode == 0, r.stderr
    return root, robot, actual


def monitor(root, joints, poses, name):
    r = run_cli("monitor", "--result", root / "cal", "--joints", joints, "--poses", poses, "--out", root / name)
    assert r.returncode == 0, r.stderr
    return r, pd.read_parquet(root / name / "monitor.parquet")


@same_worker
def test_no_change_no_alarm_and_a_chi_square_statistic(calibrated):
    root, robot, actual = calibrated
    joints, poses = write_walk(S.simulate(robot, S.Gait(duration_s=300), S.Noise.preset("paper"), seed=51,
                                          actual=actual), root / "same")
    r, table = monitor(root, joints, poses, "mon-same")
    assert len(table) > 300 and not table.alarm.any(), table[table.alarm]
    # without a change the score test's statistic is chi-square: its mean is its degrees of freedom
    # (measured: 1.06 over 375 phases)
    ratio = table.statistic.mean() / table.dof.mean()
    assert 0.8 < ratio < 1.25, ratio
    assert (root / "mon-same" / "recalibrated.urdf").read_text() == (root / "cal" / "calibrated.urdf").read_text()
    assert "no change" in r.stdout


@same_worker
def test_a_knock_is_detected_named_and_re_estimated(calibrated):
    root, robot, actual = calibrated
    changed = simulation.changed_parameters(robot, actual, CHANGE)
    sim = S.simulate(robot, S.Gait(duration_s=120), S.Noise.preset("paper"), seed=52, actual=actual,
                     change=(CHANGE_AT_S, changed))
    joints, poses = write_walk(sim, root / "knock")
    assert (root / "knock" / "changed.urdf").is_file()
    truth = pd.read_parquet(root / "knock" / "true_parameters.parquet")
    np.testing.assert_allclose(truth["changed"] - truth["actual"],
                               [CHANGE.get(n, 0.0) for n in truth["name"]], atol=1e-15)
    _, table = monitor(root, joints, poses, "mon-knock")
    alarms = table[table.alarm]
    assert len(alarms) >= 1 and (alarms.t_start_s >= CHANGE_AT_S - 1.0).all()  # none before the knock
    first = alarms.iloc[0]
    after = table[table.t_end_s > CHANGE_AT_S]
    assert after.index.get_loc(first.name) < 5  # within five single-support phases
    assert first.changed_joints.split(",")[0] == "R_AnklePitch"
    summary = json.loads((root / "mon-knock" / "monitor.json").read_text())
    assert summary["recalibrated"] and summary["alarms"][0]["joints"][0] == "R_AnklePitch"
    # the re-estimated URDF against the calibration it started from, on a held-out walk of the changed robot
    held = S.simulate(robot, S.Gait(), S.Noise(), seed=99, actual=changed)
    err_recal = held_errors(robot, held, root / "mon-knock" / "recalibrated.urdf")
    err_before = held_errors(robot, held, root / "cal" / "calibrated.urdf")
    # measured: 0.101 mm re-estimated against 0.649 mm before
    assert err_recal < 0.3 * err_before, (err_recal, err_before)


def held_errors(robot, sim, urdf_path) -> float:
    """Mean position error (mm) of a URDF's chains on every within-phase frame pair of a simulated walk."""
    other = Robot.load(RobotSpec.from_json({**robot.spec.to_json(), "urdf": str(urdf_path)}, str(urdf_path)))
    errors = []
    for foot in ("left", "right"):
        truth_chain, chain = robot.model.chains[foot], other.model.chains[foot]
        cols = [robot.joint_names.index(j) for j in chain.joint_names]
        idx = evaluate.within_phase_pairs(sim.stance, sim.camera_time_s, foot)
        qa, qb = sim.truth_q[idx[:, 0]][:, cols], sim.truth_q[idx[:, 1]][:, cols]
        errors.append(evaluate.pose_errors(truth_chain.relative_pose(qa, qb, sim.change[1] if sim.change else
                                                                     sim.actual), chain.relative_pose(qa, qb))[0])
    return float(np.concatenate(errors).mean())


def test_change_and_monitor_errors_are_one_line(tmp_path):
    for args, says in ((["--change-at", "10"], "--change"),
                       (["--change-at", "10", "--change", "L_KneePitch.vx"], "JOINT.COMPONENT=AMOUNT"),
                       (["--change-at", "10", "--change", "knee.vx=0.003"], "no such parameter")):
        r = run_cli("simulate", "--robot", "dyros_jet", "--duration", 3, *args, "--out", tmp_path / "s")
        assert one_line_error(r) and says in r.stderr, r.stderr
    r = run_cli("monitor", "--result", tmp_path / "nothing", "--joints", "j.csv", "--poses", "p.tum",
                "--out", tmp_path / "m")
    assert one_line_error(r) and "not a poecal result folder" in r.stderr
