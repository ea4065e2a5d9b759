"""The odometry's own frame (poecal.geometry.hand_eye, poecal.estimation.odometry_frame): the closed-form
hand-eye rotation against scipy, exact at and near the identity and at 180 degrees, the turn a yaw-only walk
leaves open fixed by the translations, and a calibration whose odometry reports a frame turned up to 180 degrees
from the camera link, found and calibrated as well as the unturned walk, checked against the simulated truth."""

from __future__ import annotations

import warnings

import numpy as np
import pytest
from helpers import PAPER_SIGMA
from scipy.spatial.transform import Rotation

from poecal import simulate as S
from poecal.estimation import calibration, evaluate, odometry_frame, solve
from poecal.estimation.pipeline import Inputs
from poecal.geometry import hand_eye, lie
from poecal.walking import data


def angle_between(R1, R2) -> float:
    return float(np.linalg.norm(np.asarray(lie.log_so3(R1.T @ R2)).reshape(3)))


def motions(n, seed, rot_std=0.2, axes=(1.0, 1.0, 1.0)):
    rng = np.random.default_rng(seed)
    xi = rng.normal(0, 1, (n, 6)) * np.r_[rot_std * np.asarray(axes), 0.1, 0.1, 0.1]
    return np.stack([np.asarray(lie.exp(x)) for x in xi])


TURNS = {"none": [0, 0, 0], "tiny": [1e-9, -2e-9, 0], "x90": [np.pi / 2, 0, 0], "y180": [0, np.pi, 0],
         "z180": [0, 0, np.pi], "diag180": [np.pi / np.sqrt(3)] * 3, "mixed": [0.3, -2.0, 1.1]}


@pytest.mark.parametrize("turn", list(TURNS))
def test_procrustes_matches_scipy_and_solve_recovers_any_turn(turn):
    """The Kabsch rotation equals scipy's Rotation.align_vectors on the same vectors; noise-free motions give X
    to 1e-9 at every turn (at and near zero, at 180 degrees about any axis), noisy ones within 3 std."""
    rng = np.random.default_rng(1)
    alpha = rng.normal(size=(30, 3))
    R_true = np.asarray(lie.exp_so3(TURNS[turn]))
    beta = alpha @ R_true.T + rng.normal(0, 0.01, alpha.shape)
    ref = Rotation.align_vectors(beta, alpha)[0].as_matrix()
    np.testing.assert_allclose(hand_eye.procrustes_rotation(alpha, beta), ref, atol=1e-10)
    X = np.asarray(lie.exp(np.r_[TURNS[turn], 0.03, -0.02, 0.05]))
    B = motions(40, 2)
    A = np.linalg.inv(X) @ B @ X
    fit = hand_eye.solve(A, B)
    np.testing.assert_allclose(fit.T_b_a, X, atol=1e-9)
    assert fit.rank == 3 and fit.rot_rms_rad < 1e-12
    noise = np.stack([np.asarray(lie.exp(x)) for x in rng.normal(0, 1e-3, (40, 6))])
    noisy = hand_eye.solve(A @ noise, B)
    err = np.asarray(lie.log_so3(noisy.T_b_a[:3, :3] @ X[:3, :3].T)).reshape(3)
    assert np.all(np.abs(err) < 3 * noisy.rot_std_rad + 1e-6), (err, noisy.rot_std_rad)
    assert np.all(noisy.rot_std_rad < 1e-3)


def test_a_walk_that_turns_about_one_axis():
    """Motions about z only leave the turn about z to the translations: they fix it when the body moves, and
    without translations the rotation nearest the identity is kept (its std about z infinite). No rotation at
    all is the identity."""
    X = np.asarray(lie.exp([np.pi / 2, 0.0, 0.4, 0.0, 0.0, 0.0]))
    B = motions(60, 3, axes=(0.0, 0.0, 1.0))
    fit = hand_eye.solve(np.linalg.inv(X) @ B @ X, B)
    assert angle_between(fit.T_b_a[:3, :3], X[:3, :3]) < 1e-8 and fit.rank == 3
    still = B.copy()
    still[:, :3, 3] = 0.0
    fit = hand_eye.solve(np.linalg.inv(X) @ still @ X, still)
    assert fit.rank == 2 and np.isinf(fit.rot_std_rad[2]) and np.all(np.isfinite(fit.rot_std_rad[:2]))
    R = fit.T_b_a[:3, :3]
    np.testing.assert_allclose(R[2], X[2, :3], atol=1e-9)  # what z-motions see: which axis of a turns into z
    turned = [angle_between(np.eye(3), np.asarray(lie.exp_so3([0, 0, p])) @ R) for p in np.linspace(-3, 3, 61)]
    assert angle_between(np.eye(3), R) <= min(turned) + 1e-9  # nearest the identity of all that fit
    flat = np.tile(np.eye(4), (10, 1, 1))
    assert hand_eye.solve(flat, flat).rank == 0 and np.allclose(hand_eye.solve(flat, flat).T_b_a, np.eye(4))


@pytest.fixture(scope="module")
def bent_walks(dyros, tmp_path_factory):
    """A 15 s bent DYROS-JET walk with paper noise on disk, and a noise-free held-out walk of the same robot."""
    actual = S.random_actual(dyros.model, 1)
    sim = S.simulate(dyros, S.Gait(duration_s=15), S.Noise.preset("paper"), seed=1, actual=actual)
    out = tmp_path_factory.mktemp("frame")
    S.write(sim, out)
    held = S.simulate(dyros, S.Gait(), S.Noise(), seed=2, actual=actual)
    return out, held, actual


def calibrate(dyros, folder, X, mode="auto"):
    poses = data.read_poses(folder / "camera.tum")
    data.write_tum(folder / "turned.tum", poses.time_s, poses.T_world_camera @ X)
    inputs = Inputs(robot=dyros.spec, joints=folder / "joints.csv", poses=folder / "turned.tum",
                    odometry_frame=mode)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return calibration.calibrate(inputs, solve.Settings(**PAPER_SIGMA), accept_misfit=True)


def held_out_mm(cal, held, actual, X, params=None) -> float:
    """Mean position error of the calibrated chain (ending at the odometry's frame; ``params`` default the
    calibrated ones) on every within-phase pair of the held-out walk, against the truth seen in that frame
    (X^-1 dg X)."""
    robot = cal.prepared.robot
    params = cal.result.params if params is None else params
    errs = []
    for foot in ("left", "right"):
        chain = robot.model.chains[foot]
        truth = held.robot.model.chains[foot]
        cols = [held.robot.joint_names.index(j) for j in truth.joint_names]
        idx = evaluate.within_phase_pairs(held.stance, held.camera_time_s, foot)
        qa, qb = held.truth_q[idx[:, 0]][:, cols], held.truth_q[idx[:, 1]][:, cols]
        ref = np.linalg.inv(X) @ truth.relative_pose(qa, qb, actual).reshape(-1, 4, 4) @ X
        errs.append(evaluate.pose_errors(ref, chain.relative_pose(qa, qb, params))[0])
    return float(np.concatenate(errs).mean())


@pytest.mark.slow
def test_a_turned_odometry_frame_is_found_and_calibrated(dyros, bent_walks):
    """The walk's odometry reports a frame turned 90 deg about x, 180 deg about y, 180 deg about (1,1,1) and
    (0.3, -2.0, 1.1): found to within the bent robot's own camera turn (35 mrad), added as the link Camera_odometry,
    and the
    calibrated model's held-out error against the truth is within 1.1x of the unturned walk's (under half the
    nominal's); unturned, nothing is applied and the calibration equals the URDF frame's exactly."""
    folder, held, actual = bent_walks
    plain = calibrate(dyros, folder, np.eye(4))
    urdf = calibrate(dyros, folder, np.eye(4), "urdf")
    assert not plain.odometry_frame.applied and urdf.odometry_frame is None
    assert plain.prepared.robot.spec.camera == "Camera"
    np.testing.assert_array_equal(plain.result.params, urdf.result.params)
    base = held_out_mm(plain, held, actual, np.eye(4))
    assert base < 0.5 * held_out_mm(plain, held, actual, np.eye(4), plain.prepared.model.nominal)
    for name in ("x90", "y180", "diag180", "mixed"):
        X = np.eye(4)
        X[:3, :3] = np.asarray(lie.exp_so3(TURNS[name]))
        cal = calibrate(dyros, folder, X)
        frame = cal.odometry_frame
        assert frame.applied and frame.link == "Camera_odometry" and frame.rank == 3, name
        assert cal.prepared.robot.spec.camera == "Camera_odometry"
        err = angle_between(frame.T_camera_odometry[:3, :3], X[:3, :3])
        # on the nominal camera link the frame found includes the bent robot's own mount and legs (about 20 mrad
        # here; 39 mrad through the nominal legs, before the frame is found again through the calibrated ones)
        assert err < 0.035, (name, err)
        got = held_out_mm(cal, held, actual, X)
        assert got < 1.1 * base, (name, got, base)
        assert got < 1.1 * base, (name, got, base)
        assert cal.misfit is None
    with pytest.raises(Exception, match="contradict the model"):
        inputs = Inputs(robot=dyros.spec, joints=folder / "joints.csv", poses=folder / "turned.tum",
                        odometry_frame="urdf")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            calibration.calibrate(inputs, solve.Settings(**PAPER_SIGMA))


def test_odometry_frame_names_a_free_link(dyros):
    spec = dyros.spec
    assert odometry_frame.link_name(spec) == "Camera_odometry"
    assert odometry_frame.link_name(spec, {"Camera_odometry"}) == "Camera_odometry2"


def test_the_turn_scan_equals_a_least_squares_fit_at_every_angle():
    """turn_from_translations scores every angle of its scan by one quadratic form (Rodrigues makes the
    equations affine in sin and cos); it finds the angle and variance of a brute-force scan that solves the
    translation equations by numpy's lstsq at each turned rotation, to 1e-9."""
    rng = np.random.default_rng(4)
    X = np.asarray(lie.exp(rng.normal(0, 1, 6) * np.r_[1, 1, 1, 0.1, 0.1, 0.1]))
    A = motions(40, 5, axes=(0.05, 0.05, 1.0))
    B = X @ A @ np.linalg.inv(X)
    B[:, :3, 3] += rng.normal(0, 1e-4, (40, 3))
    R0 = np.asarray(lie.exp_so3(rng.normal(0, 1, 3))).reshape(3, 3)
    u = np.array([0.2, -0.3, 0.9]) / np.linalg.norm([0.2, -0.3, 0.9])
    R, var = hand_eye.turn_from_translations(R0, u, A, B)

    def brute(phi):
        Rp = np.asarray(lie.exp_so3(u * phi)).reshape(3, 3) @ R0
        M, y = hand_eye.translation_equations(Rp, A, B)
        return float(np.sum((y - M @ np.linalg.lstsq(M, y, rcond=None)[0]) ** 2)), Rp

    grid = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    c = np.array([brute(p)[0] for p in grid])
    k = int(np.argmin(c))
    h = grid[1] - grid[0]
    cm, c0, cp = c[k - 1], c[k], c[(k + 1) % 720]
    phi = grid[k] + 0.5 * h * (cm - cp) / (cp - 2 * c0 + cm)
    c_min, R_ref = brute(phi)
    var_ref = 2 * (c_min / (3 * 40 - 4)) / ((cp - 2 * c0 + cm) / h**2)
    np.testing.assert_allclose(R, R_ref, atol=1e-9)
    assert var == pytest.approx(var_ref, rel=1e-6)
