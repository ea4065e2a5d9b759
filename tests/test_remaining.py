"""What the fit leaves against the noise the walk shows: at the noise where the model is right (a kinematic walk
with the paper's noise), above it and steady within the phases where the model's legs are not the walk's, and the
noise of a pair by its span and the odometry's kind."""

import numpy as np
import pytest

from helpers import PAPER_SIGMA, walk

from poecal import simulate as S
from poecal.estimation import noise_shape, remaining, solve


def test_a_pairs_noise_follows_its_span_and_the_odometrys_kind():
    inc = noise_shape.NoiseShape(2e-3, 1e-3, 0.0, 100)  # per increment: differences of 2 s^2 variance
    np.testing.assert_allclose(remaining.pair_noise(inc, np.array([1, 4])),
                               [[2e-3 / np.sqrt(2)] * 3 + [1e-3 / np.sqrt(2)] * 3,
                                [2 * 2e-3 / np.sqrt(2)] * 3 + [2 * 1e-3 / np.sqrt(2)] * 3])
    pose = noise_shape.NoiseShape(6e-3, 3e-3, -0.5, 100)  # per pose: 6 s^2; a pair has two poses' noise
    np.testing.assert_allclose(remaining.pair_noise(pose, np.array([1, 30])),
                               np.sqrt(2) * np.tile(np.r_[[6e-3 / np.sqrt(6)] * 3, [3e-3 / np.sqrt(6)] * 3], (2, 1)))


def test_a_walk_the_model_explains_leaves_the_noise_and_a_misfit_its_steady_part(dyros):
    sim = S.simulate(dyros, S.Gait(duration_s=15.0), S.Noise.preset("paper"), seed=4)
    prep = walk(sim)
    settings = solve.Settings(**PAPER_SIGMA)
    fit = solve.fit(dyros.model, prep.observations, settings)
    left = remaining.remaining(prep, fit.params, settings, set())
    # measured: 0.94x, 11 % steady where white noise gives 13 %; the walk's noise as the paper's uniform +-0.1 mrad,
    # +-0.2 mm (std 0.058, 0.115)
    assert 0.85 < left.over_noise < 1.15 and left.steady_share < 1.5 * left.noise_steady_share, left
    assert left.noise_rot_mrad == pytest.approx(0.1 / np.sqrt(3), rel=0.15)
    assert left.noise_trans_mm == pytest.approx(0.2 / np.sqrt(3), rel=0.15)
    assert left.causes[0][1] == 0 and left.causes[1][1] == prep.observations.total
    # the nominal model on a walk of the Table I robot: above the noise, and steady within each phase
    bent = remaining.remaining(prep, dyros.model.nominal, settings,
                               {int(p) for p in np.unique(prep.walking.pairs.phase)[::2]})
    # measured: 1.57x (consecutive pairs, 33 ms apart, see little of a bend each), 55 % steady where noise gives 13 %
    assert bent.over_noise > 1.3 and bent.steady_share > 3 * bent.noise_steady_share, bent
    assert bent.causes[0][1] + bent.causes[1][1] == prep.observations.total
    assert sum(c[2] for c in bent.causes) == pytest.approx(1.0)
    assert "x the noise the walk shows" in bent.describe()
