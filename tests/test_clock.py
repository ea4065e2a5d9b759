"""The camera clock's lag, estimated from the walk (``--clock-offset auto``)."""

from dataclasses import replace

import numpy as np
import pytest
from helpers import PAPER_SIGMA

from poecal.estimation import clock, solve
from poecal import simulate as S
from poecal.errors import InputError
from poecal.options import PairOptions
from poecal.geometry.robot import RobotSpec
from poecal.estimation import pipeline


def inputs_of(folder, **options):
    spec = RobotSpec(folder / "nominal.urdf", "L_Sole", "R_Sole", "Camera")
    return pipeline.Inputs(robot=spec, joints=folder / "joints.csv", poses=folder / "camera.tum",
                            pairs=PairOptions(**options))


def test_clock_offset_is_estimated_from_the_walk(dyros, tmp_path):
    """A camera lagging 23 ms behind the encoders: the profile of the calibrated cost over the offset has its
    minimum there, and the reported std covers the error; outside the search range it says so."""
    sim = S.simulate(dyros, S.Gait(), replace(S.Noise.preset("paper"), clock_offset_s=0.023), seed=1)
    S.write(sim, tmp_path)
    inputs = inputs_of(tmp_path)
    prep = pipeline.prepare(inputs)
    est = clock.estimate_clock_offset(prep, solve.Settings(**PAPER_SIGMA))
    print(f"clock offset: {est.offset_s * 1e3:.2f} +- {est.std_s * 1e3:.2f} ms (true 23 ms)")
    assert abs(est.offset_s - 0.023) < max(3 * est.std_s, 1e-4) and est.std_s < 3e-3
    prof = est.profile
    assert list(prof) == ["offset_s", "cost"] and (np.diff(prof["offset_s"]) > 0).all()
    assert abs(prof["offset_s"][np.argmin(prof["cost"])] - est.offset_s) < 2e-3
    assert prof["cost"][0] > 3 * prof["cost"].min() and prof["cost"][-1] > 3 * prof["cost"].min()
    with pytest.raises(InputError, match="edge of the search"):
        clock.estimate_clock_offset(pipeline.prepare(replace(inputs, pairs=PairOptions(clock_offset_s=-0.05))),
                                    solve.Settings(**PAPER_SIGMA), search_s=0.03)


def test_clock_offset_that_the_walk_does_not_determine_is_an_error(walk_files, monkeypatch):
    """A flat cost profile (joints that barely move at the camera times) gives an error, not a made-up lag."""
    from types import SimpleNamespace

    prep = pipeline.prepare(inputs_of(walk_files))
    tried = {}
    resync = clock.resynchronised

    def remember(prep, offset_s, rows):
        tried["offset_s"] = offset_s
        return resync(prep, offset_s, rows)

    def flat_near_zero(*args, **kwargs):  # the cost of a walk that cannot tell lags within 20 ms apart
        cost = 100.0 + 1e3 * max(abs(tried["offset_s"]) - 0.02, 0.0)
        return SimpleNamespace(cost_final=cost, identifiability=SimpleNamespace(rank=10))

    monkeypatch.setattr(clock, "resynchronised", remember)
    monkeypatch.setattr(clock.solve, "fit", flat_near_zero)
    with pytest.raises(InputError, match="does not determine the camera's lag"):
        clock.estimate_clock_offset(prep, solve.Settings(), search_s=0.05)


def test_an_ignored_lag_is_named_and_a_right_clock_is_not(dyros, tmp_path, walk_files):
    """An ignored 20 ms lag leaves residuals that look like noise while the calibration gets worse than nominal
    (studies/clock.toml); every calibration checks the clock at +-10 ms and warns, naming --clock-offset auto.
    The fixture's walk has no lag: no warning."""
    from helpers import run_cli

    sim = S.simulate(dyros, S.Gait(), replace(S.Noise.preset("paper"), clock_offset_s=0.020), seed=4)
    S.write(sim, tmp_path / "lag")
    args = ["--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera", "--no-report"]
    r = run_cli("calibrate", "--urdf", tmp_path / "lag" / "nominal.urdf", "--joints", tmp_path / "lag" / "joints.csv",
                "--poses", tmp_path / "lag" / "camera.tum", "--out", tmp_path / "a", *args)
    assert r.returncode == 0, r.stderr
    warning = [ln for ln in r.stderr.splitlines() if ln.startswith("poecal: warning:")]
    assert len(warning) == 1 and "--clock-offset auto" in warning[0], r.stderr
    lag_ms = float(warning[0].split("lag of about")[1].split("ms")[0])
    assert 15 <= lag_ms <= 25
    import json

    assert "clock lag" in json.loads((tmp_path / "a" / "summary.json").read_text())["clock_hint"]
    r = run_cli("calibrate", "--urdf", walk_files / "nominal.urdf", "--joints", walk_files / "joints.csv",
                "--poses", walk_files / "camera.tum", "--out", tmp_path / "b", *args)
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr


@pytest.mark.parametrize("lag_s, found", [(0.045, "about +"), (-0.06, "about -"), (0.2, "up to +160 ms tried")])
def test_a_lag_beyond_the_checks_step_is_followed_and_named(dyros, tmp_path, lag_s, found):
    """The check's parabola through +-10 ms cannot place a 45 or 60 ms lag (the cost still falls at 10 ms; it
    used to say nothing then): the check follows the falling cost outward until it rises and names the lag
    within 5 ms; a lag beyond its reach is named as a cost still falling where the check stopped."""
    sim = S.simulate(dyros, S.Gait(), replace(S.Noise.preset("paper"), clock_offset_s=lag_s), seed=4)
    S.write(sim, tmp_path)
    prep = pipeline.prepare(inputs_of(tmp_path))
    hint = clock.lag_hint(prep, solve.Settings(**PAPER_SIGMA))
    assert hint is not None and found in hint, hint
    if "about" in hint:
        assert abs(float(hint.split("about")[1].split("ms")[0]) - lag_s * 1e3) <= 5.0
