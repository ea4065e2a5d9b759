"""The noise as the walk shows it (poecal.estimation.noise_shape): the ratio of rotation to translation noise and
its kind found on simulated walks with known noise, the paper's cases left exactly as they were, and a walk whose
odometry is far noisier in rotation than stated calibrated better with the walk's ratio (against the truth)."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from poecal import simulate as S
from poecal.estimation import calibration, evaluate, noise_shape, solve
from poecal.estimation.pipeline import Inputs, phase_motions, prepare_logs
from poecal.options import Settings

NOISES = {  # name: (noise, true ratio of rotation to translation std [rad/m], kind)
    "paper": (S.Noise.preset("paper"), 0.5, "increment"),
    "gaussian": (S.Noise.preset("gaussian"), 0.5, "increment"),
    "keyframe": (S.Noise.preset("keyframe"), 0.4, "pose"),
    "rotation-heavy": (S.Noise(increment="gaussian", increment_rot=5e-4, increment_trans=1e-4), 5.0, "increment"),
}


@pytest.fixture(scope="module")
def bent(dyros):
    return S.random_actual(dyros.model, 1)


@pytest.mark.parametrize("name", list(NOISES))
def test_the_ratio_and_kind_of_known_noise(dyros, bent, name):
    """On 15 s bent DYROS-JET walks the ratio is the simulated one within 10 % (the bent legs' slow error
    cancels in the differences), and the kind is told apart (keyframe noise is per pose)."""
    noise, ratio, kind = NOISES[name]
    sim = S.simulate(dyros, S.Gait(duration_s=15), noise, seed=1, actual=bent)
    prep = prepare_logs(dyros, sim.joint_log(), sim.pose_log())
    shape = noise_shape.estimate(*phase_motions(prep))
    assert abs(shape.ratio_rad_per_m / ratio - 1) < 0.1, (name, shape)
    assert shape.kind == kind, (name, shape.lag1)
    settled, changed = noise_shape.settle(Settings(), shape)
    assert changed == (name == "rotation-heavy")
    if changed:
        assert settled.sigma_trans_m == Settings().sigma_trans_m
        assert abs(settled.sigma_rot_rad / settled.sigma_trans_m / ratio - 1) < 0.1


def test_settle_keeps_a_ratio_within_the_tolerance_and_nan():
    base = Settings()
    near = noise_shape.NoiseShape(rot_rad=1.9 * 0.5, trans_m=1.0, lag1=0.0, differences=100)
    far = noise_shape.NoiseShape(rot_rad=2.1 * 0.5, trans_m=1.0, lag1=0.0, differences=100)
    assert noise_shape.settle(base, near) == (base, False)
    assert noise_shape.settle(base, far)[1]
    nan = float("nan")
    assert noise_shape.settle(base, noise_shape.NoiseShape(nan, nan, nan, 0)) == (base, False)


@pytest.mark.slow
def test_a_walk_noisier_in_rotation_calibrates_better_with_its_own_ratio(dyros, bent, tmp_path):
    """Rotation noise 5x the stated ratio: weighted with the walk's ratio the held-out error against the truth is
    a quarter of the error weighted with the stated one (0.094 against 0.398 mm); on the paper's noise the
    calibration is exactly the stated one's."""
    def run(noise, mode, folder):
        sim = S.simulate(dyros, S.Gait(duration_s=15), noise, seed=1, actual=bent)
        S.write(sim, folder)
        inputs = Inputs(robot=dyros.spec, joints=folder / "joints.csv", poses=folder / "camera.tum", noise_ratio=mode)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            return calibration.calibrate(inputs, solve.Settings(), accept_misfit=True)

    held = S.simulate(dyros, S.Gait(), S.Noise(), seed=2, actual=bent)
    heavy = NOISES["rotation-heavy"][0]
    auto = run(heavy, "auto", tmp_path / "a")
    stated = run(heavy, "stated", tmp_path / "s")
    assert auto.noise_changed and not stated.noise_changed
    # the stated noise weights the fit; the walk's is measured all the same (what is left is told against it)
    assert stated.settings.sigma_rot_rad == solve.Settings().sigma_rot_rad
    assert stated.noise.ratio_rad_per_m == pytest.approx(auto.noise.ratio_rad_per_m)
    err_auto = evaluate.walk_errors(held, auto.result.params)[0].mean()
    err_stated = evaluate.walk_errors(held, stated.result.params)[0].mean()
    assert err_auto < 0.5 * err_stated, (err_auto, err_stated)
    paper_auto = run(S.Noise.preset("paper"), "auto", tmp_path / "pa")
    paper_stated = run(S.Noise.preset("paper"), "stated", tmp_path / "ps")
    assert not paper_auto.noise_changed
    np.testing.assert_array_equal(paper_auto.result.params, paper_stated.result.params)
