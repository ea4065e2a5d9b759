"""The odometry's scale (poecal.estimation.scale): a known scale divided out exactly, an estimated one that
follows the odometry's, and what relative poses cannot separate from a robot uniformly larger than its URDF."""

from __future__ import annotations

import warnings
from dataclasses import replace

import numpy as np
import pytest
from helpers import PAPER_SIGMA, one_line_error, run_cli

from poecal.estimation import evaluate, solve
from poecal import simulate as S
from poecal.estimation.pipeline import prepare_logs
from poecal.errors import InputError
from poecal.estimation import scale
from poecal.options import PairOptions


def scaled_poses(poses, factor):
    T = poses.T_world_camera.copy()
    T[:, :3, 3] *= factor
    return replace(poses, T_world_camera=T)


@pytest.fixture(scope="module")
def walk(dyros):
    actual = S.random_actual(dyros.model, 1)
    sim = S.simulate(dyros, S.Gait(duration_s=15), S.Noise.preset("paper"), seed=1, actual=actual)
    held = S.simulate(dyros, S.Gait(), S.Noise(), seed=2, actual=actual)
    return sim.joint_log(), sim.pose_log(), held, actual


def test_a_known_scale_is_divided_out_exactly(dyros, walk):
    """(R, t) -> (R, s t) is an automorphism of SE(3): the pairs of a walk whose odometry is 1.05x the real one,
    with the scale given, are the metric walk's, and so is the calibration."""
    joints, poses, _, _ = walk
    plain = prepare_logs(dyros, joints, poses)
    given = prepare_logs(dyros, joints, scaled_poses(poses, 1.05), PairOptions(odometry_scale=1.05))
    np.testing.assert_allclose(given.walking.pairs.dg, plain.walking.pairs.dg, atol=1e-12, rtol=0)
    settings = solve.Settings(**PAPER_SIGMA)
    a = solve.fit(plain.model, plain.observations, settings)
    b = solve.fit(given.model, given.observations, settings)
    # the same calibration: the pairs agree to rounding (1e-12), which the fit's iterations carry to a few nm,
    # far below 1e-3 of any determined parameter's std
    assert np.all(np.abs(b.params - a.params) <= 1e-3 * np.nan_to_num(a.std, nan=1.0) + 1e-12)
    assert np.abs(b.params - a.params).max() < 1e-8
    with pytest.raises(InputError, match="odometry_scale 3 is outside 0.5..2"):
        PairOptions(odometry_scale=3.0)


def test_the_estimate_follows_the_odometry_and_what_it_cannot_separate(dyros, walk):
    """Estimated on the same robot's walk with its odometry scaled by 0.9, 1 and 1.1: the estimates keep the
    ratios of the truth (the robot's own share is the same in each), the reported std covers the unscaled
    walk's offset, and with the estimate divided out the held-out error is a fraction of the unscaled-odometry
    calibration's on the scaled walks."""
    joints, poses, held, _ = walk
    settings = solve.Settings(**PAPER_SIGMA)
    found, err = {}, {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for s in (0.9, 1.0, 1.1):
            prep = prepare_logs(dyros, joints, scaled_poses(poses, s))
            found[s] = scale.estimate(prep.model, prep.walking, settings)
            at = prepare_logs(dyros, joints, scaled_poses(poses, s), PairOptions(odometry_scale=found[s].scale))
            as_given = solve.fit(prep.model, prep.observations, settings)
            fitted = solve.fit(at.model, at.observations, settings)
            err[s] = [evaluate.walk_errors(held, r.params)[0].mean() for r in (as_given, fitted)]
    for s in (0.9, 1.1):  # measured: ratios within 0.02 % of the truth
        assert found[s].scale / found[1.0].scale == pytest.approx(s, rel=2e-3)
        assert err[s][1] < 0.25 * err[s][0], err  # measured: 3.2 mm with the scale ignored, 0.18 with it
    # measured on this robot: 0.9952 +- 0.0038, its own deformation's share (held-out 0.182 mm against 0.132 with
    # the true scale): within 2 std of 1
    assert abs(found[1.0].scale - 1.0) < 2 * found[1.0].std and found[1.0].std < 0.02, found[1.0]
    # the robot's own share: its deformation projected onto the scale direction (|v_nominal| = 0.979 m)
    assert scale.length_norm(dyros.model) == pytest.approx(0.979, abs=1e-3)


def test_odometry_scale_flags(tmp_path, walk_files):
    args = ("calibrate", "--urdf", walk_files / "nominal.urdf", "--joints", walk_files / "joints.csv", "--poses",
            walk_files / "camera.tum", "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera",
            "--out", tmp_path / "r", "--no-report")
    r = run_cli(*args, "--odometry-scale", "much")
    assert one_line_error(r) and "give the odometry's translations over the real ones" in r.stderr
    r = run_cli(*args, "--odometry-scale", "auto", "--max-std", "2")
    assert one_line_error(r) and "not with --max-std" in r.stderr
    r = run_cli(*args, "--odometry-scale", "auto")
    assert r.returncode == 0 and "odometry scale   " in r.stdout, r.stderr
    import json

    summ = json.loads((tmp_path / "r" / "summary.json").read_text())
    assert summ["odometry_scale"]["estimated"] and summ["pair_options"]["odometry_scale"] == summ["odometry_scale"]["scale"]
