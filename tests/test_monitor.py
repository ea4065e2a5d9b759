"""poecal monitor: a walk replayed against a calibration, one support phase at a time: the test's statistic is
chi-square without a change (no alarm on a long walk), a knock is detected within a few phases and its joint
named, and the re-estimated URDF predicts the changed robot better than the calibration it started from."""

from __future__ import annotations

import json
import shutil
import subprocess

import numpy as np
import pandas as pd
import pytest
from helpers import MODEL_CC, one_line_error, run_cli

from poecal import datasets
from poecal.estimation import evaluate, streaming
from poecal.outputs import codegen, results
from poecal.estimation.pipeline import prepare_logs
from poecal.estimation.prior import START_STD, Groups
from poecal.estimation.residual import weights
from poecal import simulate as S
from poecal.jobs import simulation
from poecal.geometry.robot import Robot, RobotSpec
from poecal.estimation import monitoring
from poecal.estimation import pipeline
from poecal.outputs import stored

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


@pytest.fixture(scope="module")
def knock(calibrated):
    """A 120 s walk of the calibrated robot knocked at 40 s (``CHANGE``): its files and the changed model."""
    root, robot, actual = calibrated
    changed = simulation.changed_parameters(robot, actual, CHANGE)
    sim = S.simulate(robot, S.Gait(duration_s=120), S.Noise.preset("paper"), seed=52, actual=actual,
                     change=(CHANGE_AT_S, changed))
    joints, poses = write_walk(sim, root / "knock")
    return joints, poses, changed


@same_worker
def test_a_knock_is_detected_named_and_re_estimated(calibrated, knock):
    root, robot, actual = calibrated
    joints, poses, changed = knock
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
    # the 20 mrad knock reads as a rotation of that joint's origin (mrad), not as a mm-equivalent size; at the
    # alarm the window has seen part of it (measured: 4.5 mrad, 0.28 mm, the knee's origin sharing the rest)
    a = summary["alarms"][0]
    rot, trans = a["change_rot_mrad"]["R_AnklePitch"], a["change_trans_mm"]["R_AnklePitch"]
    assert rot > 2.0 and rot > 5 * trans, (rot, trans)
    # the re-estimated URDF against the calibration it started from, on a held-out walk of the changed robot
    held = S.simulate(robot, S.Gait(), S.Noise(), seed=99, actual=changed)
    err_recal = held_errors(robot, held, root / "mon-knock" / "recalibrated.urdf")
    err_before = held_errors(robot, held, root / "cal" / "calibrated.urdf")
    # measured: 0.101 mm re-estimated against 0.649 mm before
    assert err_recal < 0.3 * err_before, (err_recal, err_before)
    # and against a batch calibration (poecal calibrate from the nominal URDF) on the walk after the knock
    post = root / "post-knock"
    post.mkdir()
    log = pd.read_csv(joints)
    log[log.time >= CHANGE_AT_S].to_csv(post / "joints.csv", index=False)
    lines = poses.read_text().splitlines()
    (post / "camera.tum").write_text("\n".join(x for x in lines if x.startswith("#")
                                               or float(x.split()[0]) >= CHANGE_AT_S) + "\n")
    r = run_cli("calibrate", "--urdf", root / "train" / "nominal.urdf", "--joints", post / "joints.csv",
                "--poses", post / "camera.tum", "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera",
                "Camera", "--pelvis", "base_link", "--noise-std", NOISE_STD, "--no-report", "--out", post / "cal")
    assert r.returncode == 0, r.stderr
    err_batch = held_errors(robot, held, post / "cal" / "calibrated.urdf")
    # measured: 0.101 mm re-estimated against 0.098 mm from the batch calibration (1.04x)
    assert err_recal < 1.2 * err_batch, (err_recal, err_batch)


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


CC = shutil.which("cc") or shutil.which("gcc")


@same_worker
@pytest.mark.skipif(CC is None, reason="no C compiler")  # the python machine ships gcc
def test_the_generated_c_monitor_matches_python(calibrated, knock):
    """``poecal codegen`` of the result, compiled, replays the knocked walk pair by pair: the same statistics,
    thresholds, alarms, named joints and re-estimated models as the Python monitor (an empty phase first: the
    test of a window without information)."""
    root, _, _ = calibrated
    joints, poses, _ = knock
    r = run_cli("codegen", "--result", root / "cal", "--out", root / "c")
    assert r.returncode == 0 and "monitor_replay" in r.stdout, r.stderr
    replay = build_replay(root / "c", root)

    res = results.read(root / "cal")
    robot = Robot.load(res.robot_spec("calibrated"))
    prep, _ = stored.read_walk(res, pipeline.WalkSource(joints, poses, None, "s"), robot, "calibrated",
                                 lambda _m: None)
    mon = stored.monitor_of(res, robot, monitoring.MonitorOptions())
    expected, worst_stat, worst_p = replay_in_c_and_python(replay, mon, robot, prep.walking.pairs)
    assert expected[0][0].dof == 0 and np.isinf(expected[0][0].threshold)
    alarms = [k for k, (rep, _) in enumerate(expected) if rep.alarm]
    assert alarms and len(expected) - alarms[0] > 50  # the re-estimation ran for many phases
    assert np.abs(expected[-1][1] - mon.p_ref).max() > 1e-3  # and moved the model
    # measured: statistic 1.3e-12 relative, parameters 1e-13
    assert worst_stat < 1e-9 and worst_p < 1e-9, (worst_stat, worst_p)
    # a non-finite pair is refused, not folded into the state
    bad = subprocess.run([replay], input="left " + " ".join(["nan"] * 28) + "\n", capture_output=True, text=True)
    assert bad.returncode == 1 and "update failed" in bad.stderr
    short = subprocess.run([replay], input="left 0 0 0\n", capture_output=True, text=True)
    assert short.returncode == 1 and "expected 6 numbers for q_a, got 3" in short.stderr, short.stderr


def replay_in_c_and_python(replay, mon, robot, table):
    """A walk through the compiled ``monitor_replay`` and through :func:`streaming.update` (an empty phase
    first): ``(Python reports and models per phase, worst relative statistic difference, worst parameter
    difference)``, after checking that both agree on every phase's dof, window, alarm and named joints."""
    state = streaming.MonitorState.start(mon)
    first = next(iter(robot.model.chains))
    n = robot.model.chains[first].n_joints
    empty = {first: np.zeros((0, n))}
    expected = [(streaming.update(mon, state, empty, empty, {first: np.zeros((0, 4, 4))}), state.p.copy())]
    lines = ["end", "params"]
    for _, foot, qa, qb, dg in monitoring.walk_phases(table, robot):
        lines += [foot + " " + " ".join(repr(float(x)) for x in np.concatenate([a, b, d.ravel()]))
                  for a, b, d in zip(qa, qb, dg)]
        lines += ["end", "params"]
        expected.append((streaming.update(mon, state, {foot: qa}, {foot: qb}, {foot: dg}), state.p.copy()))
    out = subprocess.run([replay], input="\n".join(lines) + "\n", capture_output=True, text=True, check=True)
    got = out.stdout.splitlines()
    silent = subprocess.run([replay], input="", capture_output=True, text=True)  # no input is not a success
    assert silent.returncode == 2 and "no input" in silent.stderr and silent.stderr.count("\n") == 1
    assert len(got) == 2 * len(expected)
    worst_stat = worst_p = 0.0
    for k, (rep, p) in enumerate(expected):
        fields = got[2 * k].split()
        assert int(fields[0]) == k + 1
        stat, threshold = float(fields[1]), float(fields[2])
        assert (int(fields[3]), int(fields[4]), bool(int(fields[5]))) == (rep.dof, rep.window, rep.alarm), k
        assert threshold == pytest.approx(rep.threshold, rel=1e-12), k
        assert tuple(f.split("=")[0] for f in fields[6:]) == rep.changed_joints, k
        worst_stat = max(worst_stat, abs(stat - rep.statistic) / max(rep.statistic, 1.0))
        worst_p = max(worst_p, float(np.abs(np.array(got[2 * k + 1].split(), float) - p).max()))
    return expected, worst_stat, worst_p


SANITIZE = ["-fsanitize=address,undefined", "-fno-sanitize-recover=all"]


def sanitizers(build) -> list[str]:
    """The address and undefined-behaviour sanitizers' flags when this compiler has them (gcc on the python
    machine does): the monitor then runs with every out-of-bounds access and undefined operation an error."""
    probe = build / "probe.c"
    probe.write_text("int main(void) { return 0; }\n")
    ok = subprocess.run([CC, *SANITIZE, str(probe), "-o", str(build / "probe")], capture_output=True).returncode == 0
    return SANITIZE if ok and subprocess.run([str(build / "probe")]).returncode == 0 else []


def build_replay(src, build):
    """Compile a generated folder's monitor and ``monitor_replay`` into ``build`` (outside the generated folder:
    it holds only what poecal wrote); the monitor and the replay under the sanitizers when available."""
    pre = next(src.glob("*_monitor.c")).name[: -len("_monitor.c")]
    checked = sanitizers(build)
    objs = []
    for name, flags in ((f"{pre}_model.c", ["-O0"]), (f"{pre}_robot.c", ["-O1"]),
                        (f"{pre}_monitor.c", ["-O1", *checked])):
        objs.append(build / name.replace(".c", ".o"))
        cc = MODEL_CC if name.endswith("_model.c") else CC
        subprocess.run([cc, *flags, "-std=c99", "-Wall", "-Werror", "-c", src / name, "-o", objs[-1]], check=True)
    replay = build / "monitor_replay"
    subprocess.run([CC, "-O1", *checked, "-std=c99", "-Wall", "-Werror", "-I", src, "-o", replay,
                    src / "monitor_replay.c", *objs, "-lm"], check=True)
    return replay


@pytest.mark.skipif(CC is None, reason="no C compiler")
def test_the_generated_c_monitor_matches_python_on_talos(tmp_path):
    """Another robot (TALOS, 7 joints per chain): the generated monitor of a knocked walk against its nominal
    model agrees with the Python monitor phase by phase, through the alarm and the re-estimation."""
    robot = Robot.load(datasets.robot_spec("talos"))
    P = robot.model.n_params
    component = Groups.make("component", robot.model.param_names)
    mon = streaming.Monitor(robot.model, robot.model.nominal.copy(), np.eye(P) * 1e-10,
                            weights(1e-4 / np.sqrt(3), 2e-4 / np.sqrt(3)), component.expand(component.of(*START_STD)))
    changed = simulation.changed_parameters(robot, robot.model.nominal, {"leg_right_5_joint.wz": 0.02})
    sim = S.simulate(robot, S.Gait(duration_s=30), S.Noise.preset("paper"), seed=7, actual=robot.model.nominal,
                     change=(12.0, changed))
    codegen.generate(robot.model, tmp_path / "c", monitor=mon)
    replay = build_replay(tmp_path / "c", tmp_path)
    table = prepare_logs(robot, sim.joint_log(), sim.pose_log()).walking.pairs
    expected, worst_stat, worst_p = replay_in_c_and_python(replay, mon, robot, table)
    alarms = [k for k, (rep, _) in enumerate(expected) if rep.alarm]
    assert alarms and alarms[0] < len(expected) - 10 and expected[alarms[0]][0].changed_joints
    assert worst_stat < 1e-9 and worst_p < 1e-9, (worst_stat, worst_p)


@same_worker
def test_a_walk_no_kinematic_change_explains_keeps_the_last_good_model(calibrated):
    """A VO that lost its translation at 30 s and reports its last position with a little jitter (rotations
    still tracked): the monitor alarms, but its re-estimate fails the misfit checks of a calibration, so it
    keeps the result's model. Positions repeated exactly are found before that, as a frozen camera."""
    root, robot, actual = calibrated
    joints, poses = write_walk(S.simulate(robot, S.Gait(duration_s=60), S.Noise.preset("paper"), seed=53,
                                          actual=actual), root / "frozen")
    lines = poses.read_text().splitlines()
    header = [x for x in lines if x.startswith("#")]
    body = [x.split() for x in lines if not x.startswith("#")]
    lost_at = next(k for k, x in enumerate(body) if float(x[0]) >= 30.0)
    jitter = np.random.default_rng(0).normal(0.0, 2e-5, (len(body) - lost_at, 3))
    for x, e in zip(body[lost_at:], jitter):
        x[1:4] = [repr(float(v) + float(d)) for v, d in zip(body[lost_at][1:4], e)]
    poses.write_text("\n".join(header + [" ".join(x) for x in body]) + "\n")
    r, table = monitor(root, joints, poses, "mon-frozen")
    assert table.alarm.any() and (table.t_start_s[table.alarm] >= 29.0).all()
    summary = json.loads((root / "mon-frozen" / "monitor.json").read_text())
    assert not summary["recalibrated"] and "no kinematic change explains it" in summary["refused"]
    assert "poecal: warning: the walk changed after the alarm" in r.stderr
    assert (root / "mon-frozen" / "recalibrated.urdf").read_text() == (root / "cal" / "calibrated.urdf").read_text()
    for x in body[lost_at:]:  # the same positions repeated exactly: a frozen camera, its frames dropped
        x[1:4] = body[lost_at][1:4]
    poses.write_text("\n".join(header + [" ".join(x) for x in body]) + "\n")
    r, table = monitor(root, joints, poses, "mon-frozen-exact")
    assert "camera poses frozen from 30.00" in r.stderr and not table.alarm.any()
    assert table.t_end_s.max() < 30.5


def test_monitor_figure_rings_phases_above_the_threshold_inside_an_alarms_hold_off(tmp_path, monkeypatch):
    """A phase above the threshold without an alarm (the hold-off after one) is drawn as such, not as a point
    that should have raised an alarm and did not."""
    from poecal.outputs import report

    seen = {}

    def keep(plt, fig, folder, name):
        seen["legend"] = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
        plt.close(fig)
        return [name]

    monkeypatch.setattr(report, "saved", keep)
    cols = {"t_start_s": np.arange(6.0), "statistic": np.array([0.5, 3.0, 2.0, 1.5, 0.4, 0.3]),
            "threshold": np.ones(6), "foot": np.array(["left", "right"] * 3), "alarm": np.array([0, 1, 0, 0, 0, 0], bool)}
    report.monitor_figure(tmp_path, cols, [{"t_s": 1.0, "joints": ["L_KneePitch"]}])
    assert any("hold-off" in t for t in seen["legend"]), seen
    cols["statistic"] = np.array([0.5, 3.0, 0.2, 0.2, 0.4, 0.3])
    report.monitor_figure(tmp_path, cols, [{"t_s": 1.0, "joints": ["L_KneePitch"]}])
    assert not any("hold-off" in t for t in seen["legend"]), seen
