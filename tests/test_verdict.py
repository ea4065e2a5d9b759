"""``poecal validate``'s verdict (poecal.estimation.evaluate.paired_verdict): better, worse or no change beyond the
noise, over the new walk's independent support phases, right on simulated cases where the truth says which."""

from __future__ import annotations

import json
import warnings

import pyarrow.parquet as pq
import pytest
from helpers import one_line_error, run_cli

from poecal import simulate as S
from poecal.estimation import solve
from poecal.estimation.pipeline import Inputs, WalkSource
from poecal.jobs import calibrate, validate

LOUD = S.Noise(increment="gaussian", increment_rot=2e-3, increment_trans=4e-3)  # 20x the paper's


@pytest.mark.slow
def test_the_verdict_is_right_where_calibration_helps_hurts_and_changes_nothing(dyros, tmp_path):
    """A bent robot calibrated on a 15 s circle walk and validated on a turning walk: of the same robot with the
    paper's noise, better; of the unbent robot (the calibration moved towards a bend it does not have), worse; of
    the same robot with 20x the noise, no change beyond it. The verdict is printed, returned and stored in the
    table's metadata."""
    bent = S.random_actual(dyros.model, 1)

    def walk(actual, seed, name, pattern="circle", noise=S.Noise.preset("paper")):
        S.write(S.simulate(dyros, S.Gait(duration_s=15, pattern=pattern), noise, seed=seed, actual=actual),
                tmp_path / name)
        return tmp_path / name

    train = walk(bent, 11, "train")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        calibrate.run(Inputs(robot=dyros.spec, joints=train / "joints.csv", poses=train / "camera.tum"),
                      solve.Settings(), tmp_path / "cal", report=False)
    for name, actual, noise, kind in (("same robot", bent, S.Noise.preset("paper"), "better"),
                                      ("unbent robot", dyros.model.nominal, S.Noise.preset("paper"), "worse"),
                                      ("loud odometry", bent, LOUD, "no change beyond the noise")):
        test = walk(actual, 12, name, "turn", noise)
        out = validate.run(tmp_path / "cal", walk=WalkSource(test / "joints.csv", test / "camera.tum"),
                           out=tmp_path / f"v {name}")
        verdict = out["verdict"]
        assert verdict["kind"] == kind and verdict["groups"] >= 15, (name, verdict)
        meta = pq.read_schema(tmp_path / f"v {name}" / "validation.parquet").metadata
        assert json.loads(meta[b"poecal.verdict"]) == verdict
    r = run_cli("validate", "--result", tmp_path / "cal", "--joints", test / "joints.csv", "--poses",
                test / "camera.tum", "--out", tmp_path / "v cli")
    assert r.returncode == 0
    assert "verdict          no change beyond the noise: the calibrated model's errors" in r.stdout


def test_the_same_deformed_robot_walks_twice_and_validate_scores_against_its_truth(tmp_path):
    """``--deform-seed`` fixes the deformation apart from the noise's ``--seed``: two walks of one deformed robot
    (the same actual.urdf, other noise), the first calibrated, the second validated with ``--truth``: against the
    simulated robot (no odometry noise) the calibrated model is better, and its errors are below the odometry's."""
    for seed in (1, 2):
        r = run_cli("simulate", "--robot", "dyros_jet", "--actual", "random", "--deform-seed", "5", "--seed", seed,
                    "--duration", "10", "--noise", "paper", "--out", tmp_path / f"w{seed}")
        assert r.returncode == 0, r.stderr
    assert (tmp_path / "w1" / "actual.urdf").read_bytes() == (tmp_path / "w2" / "actual.urdf").read_bytes()
    assert (tmp_path / "w1" / "camera.tum").read_bytes() != (tmp_path / "w2" / "camera.tum").read_bytes()
    assert json.loads((tmp_path / "w2" / "meta.json").read_text())["deform_seed"] == 5
    r = run_cli("calibrate", "--robot", "dyros_jet", "--joints", tmp_path / "w1" / "joints.csv", "--poses",
                tmp_path / "w1" / "camera.tum", "--out", tmp_path / "cal", "--no-report")
    assert r.returncode == 0, r.stderr
    r = run_cli("validate", "--result", tmp_path / "cal", "--joints", tmp_path / "w2" / "joints.csv", "--poses",
                tmp_path / "w2" / "camera.tum", "--truth", tmp_path / "w2", "--out", tmp_path / "v")
    assert r.returncode == 0, r.stderr
    assert "vs truth, position" in r.stdout and "against truth    better" in r.stdout
    v = json.loads((tmp_path / "v" / "validation.json").read_text())
    t = v["truth"]["err_pos_mm"]
    assert t["calibrated"]["mean"] < 0.5 * t["nominal"]["mean"]
    assert t["calibrated"]["mean"] < v["err_pos_mm"]["calibrated"]["mean"]
    r = run_cli("simulate", "--robot", "dyros_jet", "--deform-seed", "5", "--duration", "2", "--out", tmp_path / "x")
    assert one_line_error(r) and "--actual random" in r.stderr
    r = run_cli("validate", "--result", tmp_path / "cal", "--joints", tmp_path / "w2" / "joints.csv", "--poses",
                tmp_path / "w2" / "camera.tum", "--truth", tmp_path / "cal", "--out", tmp_path / "v2")
    assert one_line_error(r) and "not a poecal simulate folder" in r.stderr
    r = run_cli("validate", "--result", tmp_path / "cal", "--joints", tmp_path / "w2" / "joints.csv", "--poses",
                tmp_path / "w2" / "camera.tum", "--same-tracker", "--out", tmp_path / "v3")
    assert one_line_error(r) and "--same-tracker" in r.stderr and "walking result" in r.stderr


def test_a_calibration_on_one_pattern_predicts_the_other_patterns_better_than_nominal(dyros):
    """Trained on 15 s of each pattern, DYROS-JET deformed at random (+-5 mm / +-10 mrad): the other two
    patterns' walks (other noise) and random configurations, against the truth, are all predicted better than by
    the nominal model (studies/generalisation.py measures three robots, three seeds, and Table I's deformation,
    where a circle's calibration does not carry to turning walks)."""
    from poecal.estimation import evaluate, pipeline

    actual = S.random_actual(dyros.model, 101)
    patterns = ("circle", "straight", "turn")
    tests = {p: S.simulate(dyros, S.Gait(duration_s=15, pattern=p), S.Noise.preset("paper"), seed=51, actual=actual)
             for p in patterns}
    r0 = evaluate.random_configuration_errors(dyros, dyros.model.nominal, actual, n=200).mean()
    for train in patterns:
        sim = S.simulate(dyros, S.Gait(duration_s=15, pattern=train), S.Noise.preset("paper"), seed=1, actual=actual)
        prep = pipeline.prepare_logs(dyros, sim.joint_log(), sim.pose_log())
        p = solve.fit(prep.model, prep.observations, solve.Settings()).params
        for test, tsim in tests.items():
            if test != train:
                ratio = evaluate.walk_errors(tsim, p)[0].mean() / evaluate.walk_errors(tsim, dyros.model.nominal)[0].mean()
                assert ratio < 0.8, (train, test, ratio)
        assert evaluate.random_configuration_errors(dyros, p, actual, n=200).mean() < 0.8 * r0, train


def test_two_robots_the_circle_cannot_tell_apart_need_opposite_turn_corrections():
    """The measured proof behind "never worse than nominal on the next motion" being unattainable
    (studies/generalisation_bound.py): twins of DYROS-JET's Table I robot, no more bent than it, whose circle
    odometry no 5 % test tells apart with probability above 0.3 (Neyman-Pearson, Gaussian noise); one model for
    both, any step from nominal along the circle calibration, makes one twin's turn worse and the other's better."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parent.parent / "studies" / "generalisation_bound.py"
    spec = importlib.util.spec_from_file_location("generalisation_bound", path)
    study = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(study)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        r = study.run(1)
    assert r["A"]["turn_ratio"] > 1.1  # the case: the circle calibration hurts this robot's turn
    assert r["pair"]["power_bound"] < 0.3
    for name in ("bad twin", "good twin"):
        assert r[name]["bend_max"] <= r["A"]["bend_max"]
    for alpha, (bad, good) in r["pair"]["shrunk"].items():
        assert bad > 1.0 and good < 1.0, alpha
    assert r["bad twin"]["turn_ratio"] > 1.3 and r["good twin"]["turn_ratio"] < 0.5
