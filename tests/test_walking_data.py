"""Walking data: readers and their validation errors, support rule, synchronisation, pairs."""

from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from helpers import DYROS_DIR
from scipy.spatial.transform import Rotation

from poecal.geometry import lie, urdf
from poecal.walking import data, pairs, support, sync
from poecal.geometry.chain import Model
from poecal.errors import InputError

DYROS = DYROS_DIR / "nominal.urdf"
RNG = np.random.default_rng(4)


def joints_csv(tmp_path, df, name="joints.csv"):
    p = tmp_path / name
    df.to_csv(p, index=False)
    return p


def good_joints(n=20):
    t = np.arange(n) * 0.005
    return pd.DataFrame({"time": t, "a": np.sin(t), "b": np.cos(t), "extra": 1.0})


# ------------------------------------------------------------------------------------------------------------
# joint log


def test_read_joints_csv_and_parquet(tmp_path):
    df = good_joints()
    for path in (joints_csv(tmp_path, df), tmp_path / "j.parquet"):
        if path.suffix == ".parquet":
            df.to_parquet(path)
        log = data.read_joints(path, ["b", "a"])
        np.testing.assert_array_equal(log.q[:, 0], df.b.to_numpy())
        assert log.ignored_columns == ("extra",)
    log = data.read_joints(joints_csv(tmp_path, df), ["a", "frozen_j"], frozen={"frozen_j": 0.25})
    np.testing.assert_array_equal(log.column("frozen_j"), 0.25)


@pytest.mark.parametrize("mutate,match", [
    (lambda d: d.rename(columns={"time": "stamp"}), r"no 'time' column.*rename"),
    (lambda d: d.drop(columns=["b"]), r"missing joint column\(s\) \['b'\].*freeze='JOINT=VALUE'"),
    (lambda d: d.rename(columns={"b": "bb"}), r"'b' ~ \['bb'\]"),
    (lambda d: d.assign(a=d.a.where(d.index != 5, np.nan)), r"column 'a' row 7 is nan"),
    (lambda d: d.assign(a=d.a.where(d.index != 3, np.inf)), r"column 'a' row 5 is inf"),
    (lambda d: d.assign(time=d.time.where(d.index != 6, d.time[5])), r"row 8 .* duplicate after row 7"),
    (lambda d: d.assign(time=d.time.where(d.index != 6, 0.0)), r"row 8 .* goes backwards"),
    (lambda d: d.head(3), r"only 3 joint samples"),
    (lambda d: d.assign(a=np.degrees(d.a) * 100), r"'a' reaches .* looks like degrees"),
])
def test_joint_log_errors(tmp_path, mutate, match):
    with pytest.raises(InputError, match=match) as e:
        data.read_joints(joints_csv(tmp_path, mutate(good_joints())), ["a", "b"])
    assert "joints.csv" in str(e.value) and "\n" not in str(e.value)


def test_joint_log_missing_file_and_format(tmp_path):
    with pytest.raises(InputError, match="joint log file not found"):
        data.read_joints(tmp_path / "nope.csv", ["a"])
    (tmp_path / "j.xlsx").write_text("x")
    with pytest.raises(InputError, match="unknown joint log format '.xlsx'"):
        data.read_joints(tmp_path / "j.xlsx", ["a"])


# ------------------------------------------------------------------------------------------------------------
# camera poses


def random_poses(n, rng=RNG):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.random(n, random_state=1).as_matrix()
    T[:, :3, 3] = rng.normal(size=(n, 3))
    return T


def test_tum_round_trip_and_csv(tmp_path):
    t = np.arange(10) / 30.0
    T = random_poses(10)
    data.write_tum(tmp_path / "c.tum", t, T, header="test")
    log = data.read_poses(tmp_path / "c.tum")
    np.testing.assert_allclose(log.T_world_camera, T, atol=1e-15)
    np.testing.assert_allclose(log.time_s, t, atol=1e-9)
    q = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    df = pd.DataFrame(np.c_[t, T[:, :3, 3], q], columns=list(data.TUM_COLUMNS))
    df.to_csv(tmp_path / "c.csv", index=False)
    np.testing.assert_allclose(data.read_poses(tmp_path / "c.csv").T_world_camera, T, atol=1e-15)


def tum_lines(n=5):
    return [f"{k / 30:.6f} 0 0 {k * 0.01} 0 0 0 1" for k in range(n)]


@pytest.mark.parametrize("edit,match", [
    (lambda L: L[:1], r"only 1 camera frame"),
    (lambda L: L[:2] + [L[1]] + L[3:], r"row 3 .* duplicate after row 2"),
    (lambda L: [L[0], L[2], L[1]] + L[3:], r"row 3 .* goes backwards"),
    (lambda L: L[:2] + ["0.06 0 0 0 0 0 0.5 0.5"] + L[3:], r"row 3 quaternion norm is 0.707107"),
    (lambda L: L[:2] + ["0.06 0 0 nan 0 0 0 1"] + L[3:], r"row 3 field 'tz' is not a finite number"),
    (lambda L: L[:2] + ["0.06 0 0 0 0 0 1"] + L[3:], r"line 3 has 7 fields"),
    (lambda L: L[:2] + ["0.06 0 0 x 0 0 0 1"] + L[3:], r"line 3 has a non-numeric field"),
])
def test_pose_errors(tmp_path, edit, match):
    p = tmp_path / "cam.tum"
    p.write_text("\n".join(edit(tum_lines())) + "\n")
    with pytest.raises(InputError, match=match) as e:
        data.read_poses(p)
    assert "cam.tum" in str(e.value)


def test_tum_comments_and_blank_lines(tmp_path):
    p = tmp_path / "cam.tum"
    p.write_text("# header\n\n" + "\n".join(tum_lines()) + "  # trailing\n")
    assert data.read_poses(p).time_s.size == 5


# ------------------------------------------------------------------------------------------------------------
# support rule


@pytest.fixture(scope="module")
def dyros_support() -> Model:
    robot = urdf.load(DYROS)
    return urdf.build_model(robot, {"left": ("L_Sole", "base_link"), "right": ("R_Sole", "base_link")})


def test_support_rule_hand_computed(dyros_support):
    left, right = dyros_support.chains["left"], dyros_support.chains["right"]
    z_l, z_r = support.pelvis_heights(left, right, np.zeros(6), np.zeros(6))
    # straight legs: hip 0.1119 + knee 0.339 + ankle 0.368 + sole 0.075 below the pelvis
    np.testing.assert_allclose([z_l[0], z_r[0]], [0.8939, 0.8939], atol=1e-15)
    # right hip pitch a (chain order: ankle roll, ankle pitch, knee, hip pitch, ...): the pelvis height in the
    # rotated sole frame is 0.782 (leg) + 0.1119 cos a (hip offset turned with the leg)
    a = 1.0
    q_r = np.array([0, 0, 0, a, 0, 0])
    _, z_r = support.pelvis_heights(left, right, np.zeros(6), q_r)
    np.testing.assert_allclose(z_r[0], 0.782 + 0.1119 * np.cos(a), atol=1e-14)
    foot = support.classify(np.r_[0.8939, 0.8939, 0.8939], np.r_[0.8939, 0.8939 - 0.0501, 0.8939 + 0.0501])
    assert foot.tolist() == ["double", "left", "right"]


def test_phases_min_duration_margin_and_gaps():
    foot = np.array(["left"] * 10 + ["double"] * 2 + ["right"] * 3 + ["left"] * 10)
    t = np.arange(foot.size) * 0.1
    ids, short, margin = support.phases(foot, t, min_phase_s=0.25, margin_s=0.1)
    assert short == 3  # the 0.2 s right phase
    assert margin == 4  # first and last frame of both left phases
    assert ids[0] == -1 and ids[1] == 0 and ids[8] == 0 and ids[9] == -1 and ids[16] == 1
    frame = np.arange(foot.size)
    frame[5:] += 1  # a missing camera frame splits the first phase
    ids, _, _ = support.phases(foot, t, frame)
    assert ids[4] != ids[5]


def test_contacts_override():
    f = support.from_contacts([1, 1, 0, 0], [0, 1, 1, 0])
    assert f.tolist() == ["left", "double", "right", "double"]
    f = support.from_contacts([300.0, 10.0], [5.0, 250.0], threshold=50.0)
    assert f.tolist() == ["left", "right"]


# ------------------------------------------------------------------------------------------------------------
# synchronisation


def sine_log(rate_hz=200.0, duration=2.0, noise=0.0, freq=1.0, rng=RNG):
    t = np.arange(0, duration, 1 / rate_hz)
    q = np.c_[np.sin(2 * np.pi * freq * t), np.cos(2 * np.pi * freq * t)]
    q = q + noise * rng.normal(size=q.shape)
    return data.JointLog(Path("mem"), t, ("a", "b"), q)


def test_cubic_spline_error_bound():
    log = sine_log()
    tq = RNG.uniform(0.1, 1.9, 200)
    s = sync.synchronise(log, tq)
    truth = np.c_[np.sin(2 * np.pi * tq), np.cos(2 * np.pi * tq)]
    # spline error <= 5/384 h^4 max|f''''| = 5/384 * 0.005^4 * (2 pi)^4 = 1.3e-8
    bound = 5 / 384 * 0.005**4 * (2 * np.pi) ** 4
    assert np.abs(s.q - truth).max() < bound
    assert np.abs(s.q - truth).max() > bound / 1e3  # and it is a real spline, not the truth


def test_kernel_smoothing_against_known_signals():
    t = np.arange(0, 2, 0.005)
    lin = data.JointLog(Path("mem"), t, ("a",), np.c_[3 * t - 1])
    s = sync.synchronise(lin, np.array([0.001, 0.5, 1.994]), "kernel", bandwidth_s=0.02)
    np.testing.assert_allclose(s.q[:, 0], 3 * np.array([0.001, 0.5, 1.994]) - 1, atol=1e-12)  # no boundary bias
    noisy = sine_log(noise=0.01)
    tq = np.linspace(0.2, 1.8, 400)
    truth = np.sin(2 * np.pi * tq)
    k = sync.synchronise(noisy, tq, "kernel", bandwidth_s=0.01).q[:, 0]
    c = sync.synchronise(noisy, tq, "cubic").q[:, 0]
    # predicted: local-linear bias f'' h^2 / 2 = (2 pi)^2 0.01^2 / 2 sin = 0.002 sin (RMS 0.0014); noise
    # 0.01 / sqrt(2 sqrt(pi) h / dt) = 0.0038 RMS: 0.0040 in all
    assert np.sqrt(np.mean((k - truth) ** 2)) < 0.005
    assert np.sqrt(np.mean((k - truth) ** 2)) < 0.6 * np.sqrt(np.mean((c - truth) ** 2))


def test_no_extrapolation_gaps_and_clock_offset():
    log = sine_log()
    t = log.time_s
    gap = (t > 1.0) & (t < 1.1)
    log = data.JointLog(Path("mem"), t[~gap], log.joint_names, log.q[~gap])
    tq = np.array([-0.5, 0.5, 1.05, 1.5, 2.5])
    s = sync.synchronise(log, tq)
    assert s.frame.tolist() == [1, 3] and s.dropped_outside == 2 and s.dropped_gap == 1
    shifted = sync.synchronise(log, tq - 0.25, clock_offset_s=0.25)
    np.testing.assert_allclose(shifted.q, s.q, atol=0)
    np.testing.assert_allclose(shifted.time_s, tq[[1, 3]] - 0.25)


# ------------------------------------------------------------------------------------------------------------
# pairs


def test_pairs_equal_known_relative_poses(tmp_path):
    n = 12
    increments = np.asarray(lie.exp(RNG.normal(scale=0.05, size=(n - 1, 6))))
    T = [np.asarray(lie.exp(RNG.normal(size=6)))]
    for d in increments:
        T.append(T[-1] @ d)
    T = np.asarray(T)
    phase = np.r_[[0] * 6, [-1], [1] * 5]
    foot = np.where(phase == 0, "left", np.where(phase == 1, "right", "double"))
    frame, t = np.arange(n), np.arange(n) / 30
    q = RNG.normal(size=(n, 2))

    def table(idx):
        a, b = idx[:, 0], idx[:, 1]
        return pairs.PairTable(("a", "b"), foot[a], phase[a], frame[a], frame[b], t[a], t[b], q[a], q[b],
                               pairs.relative_poses(T[a], T[b]))

    idx = pairs.frame_pairs(phase, frame, t)
    tab = table(idx)
    assert len(tab) == 5 + 4 and tab.counts()["left"] == 5
    qa, qb, dg = tab.arrays(["a", "b"])
    np.testing.assert_allclose(dg, increments[idx[:, 0]], atol=1e-12)
    np.testing.assert_array_equal(qa, q[idx[:, 0]])
    pd.DataFrame(tab.columns()).to_parquet(tmp_path / "p.parquet")
    back = pd.read_parquet(tmp_path / "p.parquet")
    assert {"t_a_s", "dg_x_m", "q_a.a", "q_b.b"} <= set(back.columns)
    again = pairs.PairTable.from_columns({c: back[c].to_numpy() for c in back.columns})
    for k in ("foot", "phase", "frame_a", "frame_b", "t_a_s", "t_b_s", "q_a", "q_b", "dg"):
        np.testing.assert_array_equal(getattr(again, k), getattr(tab, k))
    span = pairs.frame_pairs(phase, frame, t, "span", max_span_s=0.1)
    assert len(span) == (5 + 4) + (4 + 3) + (3 + 2)  # lags 1, 2, 3 frames (0.1 s) in phases of 6 and 5
    _, _, dg_span = table(span).arrays(["a", "b"])
    for (a, b), d in zip(span, dg_span):
        np.testing.assert_allclose(d, np.linalg.inv(T[a]) @ T[b], atol=1e-12)
    with pytest.raises(InputError, match="unknown pair strategy 'all'"):
        pairs.frame_pairs(phase, frame, t, "all")


def test_walking_pipeline_end_to_end(dyros_support, tmp_path):
    """A scripted step: the right knee bends, so the left sole carries the pelvis; camera = fk of the left
    chain with the sole fixed. Pairs' dg equal the chain's relative poses at the logged joint angles."""
    robot = urdf.load(DYROS)
    model = urdf.build_model(robot, {"left": ("L_Sole", "Camera"), "right": ("R_Sole", "Camera")})
    names = list(model.chains["left"].joint_names) + list(model.chains["right"].joint_names)
    t = np.arange(0, 2.0, 0.005)
    lift = 0.5 * (1 - np.cos(np.pi * t))  # 0 -> 1 -> 0 ... over 2 s
    q = np.zeros((t.size, 12))
    q[:, 2] = 0.3 * np.sin(2 * np.pi * t)  # left knee moves a little
    q[:, 6 + 2] = -1.2 * lift  # right knee (axis -y): bend
    q[:, 6 + 3] = 0.6 * lift
    jp = tmp_path / "joints.csv"
    pd.DataFrame(np.c_[t, q], columns=["time"] + names).to_csv(jp, index=False)
    cam_t = t[::6]  # 33.3 Hz, on joint samples: interpolation is exact
    T = model.chains["left"].fk(q[::6, :6])
    data.write_tum(tmp_path / "camera.tum", cam_t, T)
    wd = pairs.walking_pairs(data.read_joints(jp, names), data.read_poses(tmp_path / "camera.tum"), dyros_support)
    assert wd.summary["pairs"]["left"] > 10 and wd.summary["pairs"]["right"] == 0
    assert wd.summary["dropped_double_support"] > 0
    assert wd.summary["frames_used"] + wd.summary["dropped_double_support"] == cam_t.size
    qa, qb, dg = wd.pairs.of_foot("left").arrays(model.chains["left"].joint_names)
    np.testing.assert_allclose(dg, model.chains["left"].relative_pose(qa, qb), atol=1e-12)
    with pytest.raises(InputError, match="do not overlap the joint log"):
        pairs.walking_pairs(data.read_joints(jp, names), data.read_poses(tmp_path / "camera.tum"), dyros_support,
                            pairs.PairOptions(clock_offset_s=100.0))


# ---- dropouts: frozen odometry and stuck encoders, named and dropped ----


@pytest.fixture(scope="module")
def deformed_walk(dyros):
    from poecal import simulate as S

    actual = S.random_actual(dyros.model, 3)
    return S.simulate(dyros, S.Gait(duration_s=15), S.Noise.preset("paper"), seed=3, actual=actual), actual


def _fit(dyros, joints, poses, **settings):
    import warnings as w

    from helpers import PAPER_SIGMA

    from poecal.estimation import solve
    from poecal.estimation.pipeline import prepare_logs
    from poecal.errors import PoecalWarning

    with w.catch_warnings(record=True) as said:
        w.simplefilter("always")
        prep = prepare_logs(dyros, joints, poses)
    result = solve.fit(prep.model, prep.observations, solve.Settings(**PAPER_SIGMA, **settings))
    return prep, result, [str(x.message) for x in said if issubclass(x.category, PoecalWarning)]


def test_frozen_odometry_and_a_stuck_encoder_are_named_and_dropped(dyros, deformed_walk):
    """VO lost for 3 s (its last pose repeated) under a robust loss, and a knee encoder stuck for 3 s: both
    named, their frames dropped, and the calibration as good as on the intact walk (the issue measured 2.40 ->
    2.45 mm with the frozen poses fitted under huber)."""
    from dataclasses import replace as dc_replace

    sim, actual = deformed_walk
    joints, poses = sim.joint_log(), sim.pose_log()
    prep0, clean, said0 = _fit(dyros, joints, poses, loss="huber")
    assert not said0 and prep0.walking.summary["dropouts"] == []
    T = poses.T_world_camera.copy()
    lost = (poses.time_s >= 5.0) & (poses.time_s < 8.0)
    T[lost] = T[np.flatnonzero(lost)[0]]
    prep1, frozen, said1 = _fit(dyros, joints, dc_replace(poses, T_world_camera=T), loss="huber")
    (d,) = prep1.walking.summary["dropouts"]
    assert d["kind"] == "frozen camera" and d["t_start_s"] == pytest.approx(5.0, abs=0.04)
    # its single-support frames dropped (those of double support are not used anyway)
    assert d["t_end_s"] == pytest.approx(8.0, abs=0.04) and 30 <= d["frames"] <= lost.sum() - 1
    assert len(said1) == 1 and "camera poses frozen from 5.00" in said1[0]
    q = joints.q.copy()
    knee = joints.joint_names.index("L_KneePitch")
    held = (joints.time_s >= 6.0) & (joints.time_s < 9.0)
    q[held, knee] = q[np.flatnonzero(held)[0], knee]
    prep2, stuck, said2 = _fit(dyros, dc_replace(joints, q=q), poses)
    (d,) = prep2.walking.summary["dropouts"]
    assert d["kind"] == "stuck encoder" and d["joint"] == "L_KneePitch" and d["t_start_s"] == pytest.approx(6.0, abs=0.01)
    assert "joint 'L_KneePitch' stuck at one value" in said2[0]
    # no pair spans a dropout, and the calibrations are as good as the intact walk's
    for prep, (t0, t1) in ((prep1, (5.0, 8.0)), (prep2, (6.0, 9.0))):
        t = prep.walking.pairs
        assert not np.any((t.t_b_s > t0 + 0.05) & (t.t_a_s < t1 - 0.05))
    from poecal.estimation import evaluate
    from poecal import simulate as S

    held = S.simulate(dyros, S.Gait(), S.Noise(), seed=2, actual=actual)  # the same deformed robot walks again
    err = {k: evaluate.walk_errors(held, r.params)[0].mean()
           for k, r in (("clean", clean), ("frozen", frozen), ("stuck", stuck))}
    nominal = evaluate.walk_errors(held, dyros.model.nominal)[0].mean()
    # measured: nominal 0.80, intact 0.252, frozen 0.286 (3 of its 15 s dropped), stuck 0.258 mm
    assert err["clean"] < 0.5 * nominal
    assert err["frozen"] < 1.2 * err["clean"] and err["stuck"] < 1.2 * err["clean"], (err, nominal)


def test_a_stray_quote_in_the_header_and_a_bad_cell_are_one_line(tmp_path):
    """Found by the fuzz test: a header whose last name opens a quote, and a cell that is not a number, named
    by its line and column (the search for the bad line read the header as a quoted field running on)."""
    from poecal.errors import InputError
    from poecal.walking import data

    path = tmp_path / "j.csv"
    path.write_bytes(b'time,a,"b\n0,0.1,\x00.2\n0.005,0.11,0.21\n0.01,0.12,0.22\n')
    with pytest.raises(InputError, match=r"j.csv: column 'b' line 2 is '\\x00.2', not a number"):
        data.read_columns(path, "joint", ["time", "a", "b"], required=["time"])


def test_camera_poses_read_the_same_in_every_layout_and_rows_are_named_by_their_line(tmp_path):
    """TUM poses as poecal writes them (comment lines, then rows one space apart) go through pyarrow's CSV
    reader; comments or blank lines among the rows, commas, tabs and double spaces through the general reader:
    the same numbers (compared with numpy's reader) in every layout, and a bad row named by its file line."""
    from poecal.walking import data as data_mod

    rng = np.random.default_rng(8)
    n = 50
    quat = rng.normal(size=(n, 4))
    quat /= np.linalg.norm(quat, axis=1, keepdims=True)
    vals = np.c_[np.arange(n) * 0.033 + 1.0, rng.normal(size=(n, 3)), quat]
    rows = [" ".join(repr(float(x)) for x in r) for r in vals]
    layouts = {
        "plain": "# header\n# timestamp tx ty tz qx qy qz qw\n" + "\n".join(rows) + "\n",
        "no_header": "\n".join(rows),
        "comment_among_rows": "\n".join(rows[:10]) + "\n# a note\n" + "\n".join(rows[10:]) + "\n",
        "blank_line": "\n".join(rows[:10]) + "\n\n" + "\n".join(rows[10:]) + "\n",
        "commas": "\n".join(r.replace(" ", ",") for r in rows),
        "tabs": "\n".join(r.replace(" ", "\t") for r in rows),
        "double_spaces": "\n".join(r.replace(" ", "  ") for r in rows),
        "crlf": "# header\r\n" + "\r\n".join(rows) + "\r\n",
    }
    expected = data_mod.poses_from_array(tmp_path / "x.tum", vals)
    for name, text in layouts.items():
        path = tmp_path / f"{name}.tum"
        path.write_text(text, newline="")
        got = data_mod.read_poses(path)
        np.testing.assert_array_equal(got.time_s, expected.time_s, err_msg=name)
        np.testing.assert_array_equal(got.T_world_camera, expected.T_world_camera, err_msg=name)
    bad = vals.copy()
    bad[7, 4:] *= 2.0  # a quaternion of norm 2 on data row 8, file line 10 after the two comment lines
    path = tmp_path / "bad.tum"
    path.write_text("# header\n# timestamp tx ty tz qx qy qz qw\n" +
                    "\n".join(" ".join(repr(float(x)) for x in r) for r in bad) + "\n")
    with pytest.raises(InputError, match=r"bad\.tum: row 10 quaternion norm is 2"):
        data_mod.read_poses(path)
    import subprocess
    import sys

    code = ("import sys; from poecal.walking import data; "
            f"p = data.read_poses({str(tmp_path / 'plain.tum')!r}); print(len(p.time_s), 'pandas' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.split() == [str(n), "False"]  # (pyarrow's ChunkedArray.to_numpy loads pandas: 0.3 s)
