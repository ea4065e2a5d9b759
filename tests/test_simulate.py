"""The walking simulator against its own truth: consistency of the virtual measurements and noise statistics."""

import json

import numpy as np
import pandas as pd
import pytest
from helpers import DYROS_DIR, REPO, one_line_error, run_cli

from poecal.estimation import residual
from poecal.geometry import lie, urdf
from poecal.walking import data, pairs
from poecal import simulate as S
from poecal.errors import InputError
from poecal.geometry.robot import RobotSpec


@pytest.fixture(scope="module")
def robot(dyros):
    return dyros


@pytest.fixture(scope="module")
def clean(robot):
    return S.simulate(robot, S.Gait(), S.Noise.preset("none"), seed=1)


@pytest.fixture(scope="module")
def paper(robot):
    return S.simulate(robot, S.Gait(), S.Noise.preset("paper"), seed=1)


def pipeline(sim, tmp_path, **kw):
    """The pairs of a simulation written to files and read back."""
    S.write(sim, tmp_path)
    robot = sim.robot
    return pairs.walking_pairs(data.read_joints(tmp_path / "joints.csv", robot.joint_names),
                               data.read_poses(tmp_path / "camera.tum"), robot.support, pairs.PairOptions(**kw))


def truth_residuals(sim, wd, foot):
    chain = sim.robot.model.chains[foot]
    t = wd.pairs.of_foot(foot)
    a, b = t.frame_a, t.frame_b
    cols = [sim.robot.joint_names.index(j) for j in chain.joint_names]
    qa, qb = sim.truth_q[a][:, cols], sim.truth_q[b][:, cols]
    dg_meas = np.linalg.inv(sim.T_world_camera[a]) @ sim.T_world_camera[b]
    r = residual.relative_residuals(chain, qa, qb, dg_meas, sim.actual, jacobian=False)
    return r, chain.relative_pose(qa, qb, sim.actual), a


def test_circle_walk_pairs_and_joint_motion(clean, tmp_path):
    wd = pipeline(clean, tmp_path)
    left, right = wd.summary["pairs"]["left"], wd.summary["pairs"]["right"]
    print(f"DYROS-JET 15 s circle, eps 0.05 m: {left} left / {right} right pairs (paper: 80 / 68)")
    assert 60 <= left <= 100 and 50 <= right <= 90
    ranges = clean.joint_ranges()
    assert len(ranges) == 12 and min(ranges.values()) > 0.05, ranges
    # within the URDF joint limits everywhere
    lim = urdf.joint_limits(clean.robot.description, clean.robot.joint_names)
    assert np.all(clean.joint_q >= lim[:, 0] - 1e-9) and np.all(clean.joint_q <= lim[:, 1] + 1e-9)
    # the geometric rule only keeps frames of the gait's true single support
    used = wd.frames["phase"] >= 0
    assert (clean.stance[wd.frames["frame"][used]] == wd.frames["foot"][used]).all()


def test_noise_free_residuals_vanish_with_actual_model_and_true_angles(clean, tmp_path):
    wd = pipeline(clean, tmp_path)
    for foot in ("left", "right"):
        r, _, _ = truth_residuals(clean, wd, foot)
        assert np.abs(r).max() < 1e-12


def test_paper_noise_residual_equals_injected_noise(paper, tmp_path):
    wd = pipeline(paper, tmp_path)
    for foot in ("left", "right"):
        r, dg_true, a = truth_residuals(paper, wd, foot)
        # dg_meas = dg e^[xi_e]  =>  log(dg_meas dg^-1) = Ad(dg) xi_e
        expected = np.einsum("nij,nj->ni", np.asarray(lie.adjoint(dg_true)), paper.increment_xi[a])
        np.testing.assert_allclose(r, expected, atol=1e-12, rtol=0)
        assert np.abs(r).max() > 1e-5


def test_reference_sole_is_fixed_in_the_world_during_each_phase(clean):
    """W = T_world_camera g_actual(q)^-1 is constant while a sole is the reference."""
    m = clean.robot.model
    names = clean.robot.joint_names
    W = []
    for k, foot in enumerate(clean.reference_foot):
        c = m.chains[foot]
        q = clean.truth_q[k, [names.index(j) for j in c.joint_names]]
        W.append(clean.truth_T_world_camera[k] @ np.linalg.inv(c.fk(q, clean.actual)))
    W = np.asarray(W)
    change = np.flatnonzero(clean.reference_foot[1:] != clean.reference_foot[:-1]) + 1
    for seg in np.split(np.arange(len(W)), change):
        np.testing.assert_allclose(W[seg], W[seg[0]][None].repeat(len(seg), 0), atol=1e-12)
    assert change.size == 18  # one per landing: (15 s - 0.2 s) / 0.8 s steps
    # the camera trajectory is continuous across switches
    jumps = np.linalg.norm(np.diff(clean.truth_T_world_camera[:, :3, 3], axis=0), axis=1)
    assert jumps.max() < 0.05


def test_increment_noise_statistics(robot):
    rng = np.random.default_rng(0)
    n = 200000
    xi = S.increment_noise(S.Noise.preset("paper"), n, rng)
    assert np.abs(xi[:, :3]).max() <= 1e-4 and np.abs(xi[:, 3:]).max() <= 2e-4
    np.testing.assert_allclose(xi.mean(0), 0, atol=3 * 2e-4 / np.sqrt(3 * n))
    np.testing.assert_allclose(xi.std(0), np.r_[[1e-4 / np.sqrt(3)] * 3, [2e-4 / np.sqrt(3)] * 3], rtol=0.01)
    g = S.increment_noise(S.Noise(increment="gaussian", increment_rot=3e-4, increment_trans=1e-3), n, rng)
    np.testing.assert_allclose(g.std(0), np.r_[[3e-4] * 3, [1e-3] * 3], rtol=0.01)
    o = S.increment_noise(S.Noise(outlier_fraction=0.02, outlier_rot=0.02, outlier_trans=0.03), n, rng)
    hit = np.abs(o).max(1) > 0
    assert abs(hit.mean() - 0.02) < 0.002
    assert np.all(np.abs(o[hit, :3]) >= 0.01 - 1e-15) and np.all(np.abs(o[hit, 3:]) <= 0.03)


def test_pose_encoder_and_clock_noise(robot):
    noise = S.Noise(pose_rot_std=2e-4, pose_trans_std=5e-4, encoder_std_rad=1e-3, clock_offset_s=0.02)
    sim = S.simulate(robot, S.Gait(duration_s=6.0), noise, seed=3)
    xi = np.asarray(lie.log(np.linalg.inv(sim.truth_T_world_camera) @ sim.T_world_camera))
    np.testing.assert_allclose(xi, sim.pose_xi, atol=1e-12)
    np.testing.assert_allclose(xi.std(0), np.r_[[2e-4] * 3, [5e-4] * 3], rtol=0.15)
    clean = S.simulate(robot, S.Gait(duration_s=6.0), S.Noise(), seed=3)
    enc = sim.joint_q - clean.joint_q
    np.testing.assert_allclose(enc.std(), 1e-3, rtol=0.05)
    np.testing.assert_allclose(clean.camera_time_s - sim.camera_time_s, 0.02, atol=1e-12)
    quant = S.simulate(robot, S.Gait(duration_s=2.0), S.Noise(encoder_resolution_rad=2 * np.pi / 4096), seed=3)
    steps = quant.joint_q / (2 * np.pi / 4096)
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-9)


def test_deterministic_per_seed(robot):
    a = S.simulate(robot, S.Gait(duration_s=3.0), S.Noise.preset("paper"), seed=7)
    b = S.simulate(robot, S.Gait(duration_s=3.0), S.Noise.preset("paper"), seed=7)
    c = S.simulate(robot, S.Gait(duration_s=3.0), S.Noise.preset("paper"), seed=8)
    np.testing.assert_array_equal(a.T_world_camera, b.T_world_camera)
    assert np.abs(a.T_world_camera - c.T_world_camera).max() > 1e-6


@pytest.mark.parametrize("pattern", ["straight", "turn"])
def test_other_patterns_and_tilt(robot, pattern):
    sim = S.simulate(robot, S.Gait(pattern=pattern, duration_s=4.0, tilt_rad=0.03), S.Noise(), seed=1)
    r = sim.joint_ranges()
    assert all(v > 0.01 for k, v in r.items() if pattern == "turn" or "Yaw" not in k)
    if pattern == "turn":
        assert r["L_HipYaw"] > 0.1
    path_end = sim.truth_T_world_camera[-1]
    heading = np.arctan2(path_end[1, 0], path_end[0, 0])
    assert np.isfinite(heading)


def test_random_actual_model(robot):
    p = S.random_actual(robot.model, seed=4)
    d = (p - robot.model.nominal).reshape(-1, 6)
    assert np.abs(d[:, :3]).max() <= 0.010 and np.abs(d[:, 3:]).max() <= 0.005
    assert np.abs(d).min() > 0  # every origin of both legs and the camera mount
    np.testing.assert_array_equal(S.random_actual(robot.model, seed=4), p)


def test_bad_gait_and_noise_options(robot):
    with pytest.raises(InputError, match="unknown walking pattern 'zigzag'"):
        S.Gait(pattern="zigzag")
    with pytest.raises(InputError, match="unknown noise preset"):
        S.Noise.preset("loud")
    with pytest.raises(InputError, match="outside its limits|unreachable"):
        S.simulate(robot, S.Gait(duration_s=2.0, step_height_m=0.5), S.Noise(), seed=1)
    with pytest.raises(InputError, match="no robot.json"):
        RobotSpec.from_dir(REPO / "datasets")


def test_simulate_command_writes_consistent_files(tmp_path):
    out = tmp_path / "sim"
    r = run_cli("simulate", "--robot", DYROS_DIR, "--pattern", "circle", "--duration", "4", "--noise", "paper",
                "--seed", "1", "--out", out)
    assert r.returncode == 0, r.stderr
    assert "single-support pairs" in r.stdout and "joint range" in r.stdout
    for name in ("joints.csv", "camera.tum", "nominal.urdf", "actual.urdf", "true_parameters.parquet", "meta.json"):
        assert (out / name).exists(), name
    meta = json.loads((out / "meta.json").read_text())
    assert meta["seed"] == 1 and meta["noise"]["increment"] == "uniform" and meta["camera_rate_hz"] == 30.0
    assert len(meta["truth"]["q_rad"]) == len(meta["truth"]["camera_time_s"]) == 121
    truth = pd.read_parquet(out / "true_parameters.parquet")
    assert list(truth.columns) == ["name", "joint", "component", "unit", "nominal", "actual"]
    # actual.urdf is the nominal URDF with the actual origins: its own model has the true parameters
    spec = RobotSpec.from_dir(DYROS_DIR)
    act = urdf.build_model(urdf.load(out / "actual.urdf"), {"left": (spec.left_foot, spec.camera),
                                                           "right": (spec.right_foot, spec.camera)})
    np.testing.assert_allclose(act.nominal, truth.actual.to_numpy(), atol=1e-12)
    assert (out / "joints.csv").stat().st_mode & 0o044  # readable by others, like any other output file


def test_jvrc_walk_with_torso_and_head_motion(jvrc):
    """Any robot from a URDF: JVRC-1, whose camera path runs through three waist and three neck joints."""
    robot = jvrc
    actual = S.random_actual(robot.model, 2)
    sim = S.simulate(robot, S.Gait(duration_s=4.0, step_height_m=0.08, upper_body_rad=0.1), S.Noise(), seed=2,
                     actual=actual)
    ranges = sim.joint_ranges()
    assert len(ranges) == 18 and min(ranges.values()) > 0.05, ranges
    lim = urdf.joint_limits(robot.description, robot.joint_names)
    assert np.all(sim.joint_q >= lim[:, 0] - 1e-9) and np.all(sim.joint_q <= lim[:, 1] + 1e-9)
    wd = pairs.walking_pairs(sim.joint_log(), sim.pose_log(), robot.support)
    assert wd.summary["pairs"]["left"] > 5 and wd.summary["pairs"]["right"] > 5
    for foot in ("left", "right"):
        r, _, _ = truth_residuals(sim, wd, foot)
        assert np.abs(r).max() < 1e-12


def test_every_shipped_robot_simulates_with_the_documented_command(tmp_path):
    """``poecal simulate --robot NAME`` needs no ``--actual``: a setup with an actual_parameters table (DYROS-JET)
    walks it, the others a seeded random deformation; asking a setup without a table for it is one line naming
    ``--actual random``."""
    for name in ("talos", "g1", "dyros_jet"):
        r = run_cli("simulate", "--robot", name, "--duration", 2, "--out", tmp_path / name)
        assert r.returncode == 0, (name, r.stderr)
        truth = pd.read_parquet(tmp_path / name / "true_parameters.parquet")
        if name == "dyros_jet":
            table = pd.read_csv(DYROS_DIR / "actual_parameters.csv").set_index("name").actual
            assert (truth.set_index("name").actual == table.loc[truth.name].to_numpy()).all()
        else:
            assert 0.001 < (truth.actual - truth.nominal).abs().max() < 0.1  # deformed by millimetres
    r = run_cli("simulate", "--robot", "talos", "--duration", 2, "--actual", "table", "--out", tmp_path / "t")
    assert one_line_error(r) and "--actual random" in r.stderr and "site-packages" not in r.stderr, r.stderr


def test_a_pelvis_link_turned_from_the_soles_walks_the_same(dyros):
    """The gait walks the soles' frame; a pelvis link facing backwards (as iCub's root_link does) is that frame
    turned: DYROS-JET with its pelvis declared as a link turned 180 degrees about z on base_link walks with the
    same joint angles and camera poses (to rounding), instead of asking its hip yaw joints for pi."""
    from dataclasses import replace

    from poecal.geometry.robot import FixedLink, Robot

    turned = Robot.load(replace(dyros.spec, pelvis="pelvis_backwards",
                                add_links=(FixedLink("pelvis_backwards", "base_link", rpy=(0.0, 0.0, np.pi)),)))
    gait = S.Gait(duration_s=4)
    a, b = S.simulate(dyros, gait, S.Noise(), seed=1), S.simulate(turned, gait, S.Noise(), seed=1)
    np.testing.assert_allclose(b.joint_q, a.joint_q, atol=1e-12, rtol=0)
    np.testing.assert_allclose(b.T_world_camera, a.T_world_camera, atol=1e-12, rtol=0)
