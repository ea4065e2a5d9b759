"""Mimic joints on calibrated chains (URDF ``<mimic>``: ``q = multiplier * q_leader + offset``): a lifting column
whose lower stages follow the top one (two mimic stages) under an arm, checked against yourdfpy, which
implements ``<mimic>`` itself; its tracker calibration from a file with only the leading joint's column, its
calibrated URDF through yourdfpy again, the generated C, and a walking chain through a mimic joint (JVRC-1's
neck following its waist)."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from helpers import one_line_error, run_cli

from poecal import datasets
from poecal import simulate as S
from poecal.errors import InputError
from poecal.estimation import evaluate, tracker_fit
from poecal.geometry import urdf
from poecal.geometry.chain import Mimic
from poecal.geometry.robot import Robot
from poecal.outputs import results
from poecal.walking import data

yourdfpy = pytest.importorskip("yourdfpy")

#: A lifting column of three prismatic stages, the lower two following the top one (the middle at half its
#: travel plus 1 cm, the lower at its travel plus 1.5 cm), and a three-joint arm.
COLUMN_URDF = """<?xml version="1.0"?>
<robot name="column_arm">
  <link name="base_link"/>
  <link name="column_lower"/>
  <link name="column_middle"/>
  <link name="column_top"/>
  <link name="upper_arm"/>
  <link name="forearm"/>
  <link name="hand"/>
  <link name="tool"/>
  <joint name="column_lower_joint" type="prismatic">
    <parent link="base_link"/><child link="column_lower"/>
    <origin xyz="0.1 0.0 0.3" rpy="0 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="0.6" effort="100" velocity="0.1"/>
    <mimic joint="column_top_joint" multiplier="1.0" offset="0.015"/>
  </joint>
  <joint name="column_middle_joint" type="prismatic">
    <parent link="column_lower"/><child link="column_middle"/>
    <origin xyz="0.0 0.01 0.25" rpy="0.01 0 0"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="0.3" effort="100" velocity="0.1"/>
    <mimic joint="column_top_joint" multiplier="0.5" offset="0.01"/>
  </joint>
  <joint name="column_top_joint" type="prismatic">
    <parent link="column_middle"/><child link="column_top"/>
    <origin xyz="0.0 0.0 0.25" rpy="0 0.02 0"/><axis xyz="0 0 1"/>
    <limit lower="0" upper="0.3" effort="100" velocity="0.1"/>
  </joint>
  <joint name="shoulder_joint" type="revolute">
    <parent link="column_top"/><child link="upper_arm"/>
    <origin xyz="0.05 0.0 0.1" rpy="0 0 0.3"/><axis xyz="0 0 1"/>
    <limit lower="-2.5" upper="2.5" effort="10" velocity="1"/>
  </joint>
  <joint name="elbow_joint" type="revolute">
    <parent link="upper_arm"/><child link="forearm"/>
    <origin xyz="0.3 0.0 0.0" rpy="0 0 0"/><axis xyz="0 1 0"/>
    <limit lower="-2.0" upper="2.0" effort="10" velocity="1"/>
  </joint>
  <joint name="wrist_joint" type="revolute">
    <parent link="forearm"/><child link="hand"/>
    <origin xyz="0.25 0.0 0.0" rpy="0 0 0"/><axis xyz="1 0 0"/>
    <limit lower="-2.5" upper="2.5" effort="10" velocity="1"/>
  </joint>
  <joint name="tool_joint" type="fixed">
    <parent link="hand"/><child link="tool"/>
    <origin xyz="0.08 0.0 0.02" rpy="0 0 0"/>
  </joint>
</robot>
"""
LEADERS = ("column_top_joint", "shoulder_joint", "elbow_joint", "wrist_joint")
MARKERS = np.array([[0.02, 0.0, 0.05], [-0.03, 0.04, 0.06], [0.0, -0.05, 0.08]])  # in the tool
X_TRUE = np.eye(4)
X_TRUE[:3, 3] = [1.5, -0.4, 0.2]  # the tracker's origin in the base


def _ydf(text: str, tmp_path: Path, name: str):
    path = tmp_path / name
    path.write_text(text)
    return yourdfpy.URDF.load(str(path), load_meshes=False, build_collision_scene_graph=False,
                              load_collision_meshes=False)


def _leader_postures(n: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return np.column_stack([rng.uniform(0.0, 0.3, n), rng.uniform(-2.0, 2.0, (n, 3))])


def _marker_points(ref, q_leaders: np.ndarray) -> np.ndarray:
    """The markers in the tracker's frame, from yourdfpy's kinematics (which applies <mimic> itself)."""
    out = []
    for q in q_leaders:
        ref.update_cfg(dict(zip(LEADERS, q)))
        T = np.linalg.inv(X_TRUE) @ ref.get_transform("tool", "base_link")
        out.append(MARKERS @ T[:3, :3].T + T[:3, 3])
    return np.asarray(out)


def test_a_column_with_two_mimic_stages_follows_its_leader_as_yourdfpy_says(tmp_path):
    path = tmp_path / "c.urdf"
    path.write_text(COLUMN_URDF)
    desc = urdf.load(path)
    model = urdf.build_model(desc, {"arm": ("base_link", "tool")})
    chain = model.chains["arm"]
    assert model.mimic == {"column_lower_joint": Mimic("column_top_joint", 1.0, 0.015),
                           "column_middle_joint": Mimic("column_top_joint", 0.5, 0.01)}
    expansion = model.expansion(chain.joint_names)
    assert expansion.inputs == LEADERS
    ref = _ydf(COLUMN_URDF, tmp_path, "ref.urdf")
    assert tuple(ref.actuated_joint_names) == LEADERS
    q = _leader_postures(20, 1)
    T = chain.fk(expansion.apply(q))
    for k in range(q.shape[0]):
        ref.update_cfg(dict(zip(LEADERS, q[k])))
        np.testing.assert_allclose(T[k], ref.get_transform("tool", "base_link"), atol=1e-12, rtol=0)
    # a joint log needs only the leaders' columns; the mimic joints' values follow
    csv = data.write_measurements(tmp_path / "m.csv", LEADERS, q, _marker_points(ref, q))
    meas = data.read_measurements(csv, chain.joint_names, {}, model.mimic)
    np.testing.assert_allclose(meas.q, expansion.apply(q), atol=1e-15)
    # a log that also has a mimic joint's column must agree with the URDF's <mimic>, else one line says so
    import pandas as pd

    df = pd.read_csv(csv)
    df["column_middle_joint"] = 0.5 * df["column_top_joint"] + 0.01
    df.to_csv(tmp_path / "agree.csv", index=False)
    data.read_measurements(tmp_path / "agree.csv", chain.joint_names, {}, model.mimic)
    df["column_middle_joint"] = 0.7 * df["column_top_joint"]
    df.to_csv(tmp_path / "disagree.csv", index=False)
    with pytest.raises(InputError, match=r"column 'column_middle_joint' is up to .* <mimic>; fix") as e:
        data.read_measurements(tmp_path / "disagree.csv", chain.joint_names, {}, model.mimic)
    assert "\n" not in str(e.value)
    # a mimic of a mimic (which yourdfpy does not follow) is the composition: the lower stage at twice the
    # middle's travel minus 5 mm is the lower stage above
    chained = tmp_path / "chained.urdf"
    chained.write_text(COLUMN_URDF.replace('<mimic joint="column_top_joint" multiplier="1.0" offset="0.015"/>',
                                           '<mimic joint="column_middle_joint" multiplier="2.0" offset="-0.005"/>'))
    m2 = urdf.build_model(urdf.load(chained), {"arm": ("base_link", "tool")})
    lower = m2.mimic["column_lower_joint"]
    assert lower.leader == "column_top_joint" and lower.multiplier == 1.0 and lower.offset == pytest.approx(0.015)
    np.testing.assert_allclose(m2.chains["arm"].fk(m2.expansion(chain.joint_names).apply(q)), T, atol=1e-12)
    # freezing the leader freezes its followers at their values
    frozen = urdf.build_model(desc, {"arm": ("base_link", "tool")}, {"column_top_joint": 0.2})
    assert frozen.mimic == {} and frozen.chains["arm"].joint_names == LEADERS[1:]
    ref.update_cfg(dict(zip(LEADERS, [0.2, 0.4, -0.3, 1.0])))
    np.testing.assert_allclose(frozen.chains["arm"].fk([0.4, -0.3, 1.0]), ref.get_transform("tool", "base_link"),
                               atol=1e-12, rtol=0)


@pytest.mark.parametrize("bad, message", [
    ('<mimic joint="nope"/>', "no such joint"),
    ('<mimic joint="column_middle_joint"/>', "cycle"),
    ('<mimic joint="column_top_joint" multiplier="x"/>', "multiplier"),
])
def test_a_broken_mimic_on_a_chain_is_a_one_line_error_naming_the_joint(tmp_path, bad, message):
    text = COLUMN_URDF.replace('<mimic joint="column_top_joint" multiplier="0.5" offset="0.01"/>', bad)
    path = tmp_path / "bad.urdf"
    path.write_text(text)
    with pytest.raises(InputError, match=message) as err:
        urdf.build_model(urdf.load(path), {"arm": ("base_link", "tool")})
    assert "column_middle_joint" in str(err.value) and "\n" not in str(err.value)
    if "multiplier" not in message:  # a mimic off the chains says nothing
        urdf.build_model(urdf.load(path), {"arm": ("column_top", "tool")})


def test_a_column_with_mimic_stages_calibrates_from_the_leaders_columns_and_yourdfpy_confirms_it(tmp_path):
    """A deformed column-and-arm (every origin, mimic stages included, off by up to 5 mm / 10 mrad), measured
    by a tracker at 60 postures (three markers, 0.1 mm noise) through yourdfpy's kinematics of the deformed
    URDF; the file has only the leading joints' columns. The calibration predicts held-out postures far better
    than nominal, and its calibrated URDF, read back by yourdfpy, predicts new postures to the noise."""
    nominal_path = tmp_path / "nominal.urdf"
    nominal_path.write_text(COLUMN_URDF)
    desc = urdf.load(nominal_path)
    model = urdf.build_model(desc, {"arm": ("base_link", "tool")})
    actual = S.random_actual(model, 7)
    truth = _ydf(urdf.export_text(model, actual), tmp_path, "actual.urdf")
    q = _leader_postures(60, 2)
    rng = np.random.default_rng(3)
    points = _marker_points(truth, q) + rng.normal(0.0, 1e-4, (60, 3, 3))
    csv = data.write_measurements(tmp_path / "postures.csv", LEADERS, q, points)
    assert "column_middle_joint" not in csv.read_text().splitlines()[0]
    out = tmp_path / "out"
    r = run_cli("calibrate-tracker", "--urdf", nominal_path, "--base", "base_link", "--tool", "tool",
                "--measurements", csv, "--out", out, "--noise-std", "0.1mm,1mrad", "--no-report")
    assert r.returncode == 0, r.stderr
    summ = json.loads((out / "summary.json").read_text())
    h = summ["cross_validation"]["heldout_pos_mm"]
    assert h["calibrated_mean"] < 0.3 < 2.0 < h["nominal_mean"], h
    # the calibrated URDF (mimic stages and all) through yourdfpy, with the fitted frames
    calibrated = yourdfpy.URDF.load(str(out / "calibrated.urdf"), load_meshes=False,
                                    build_collision_scene_graph=False, load_collision_meshes=False)
    res = tracker_fit.frames_from_table(results.read(out).columns("frames_fitted"), "calibrated")
    q_new = _leader_postures(100, 9)
    exact = _marker_points(truth, q_new)
    pred = []
    for qk in q_new:
        calibrated.update_cfg(dict(zip(LEADERS, qk)))
        T = np.linalg.inv(res["X"]) @ calibrated.get_transform("tool", "base_link")
        pred.append(res["markers"] @ T[:3, :3].T + T[:3, 3])
    err_mm = np.linalg.norm(np.asarray(pred) - exact, axis=2).mean() * 1e3
    assert err_mm < 0.3, err_mm


def test_generated_c_takes_the_leading_joints_of_a_chain_with_mimic_joints(tmp_path):
    """The generated FK takes the values a log has (the leaders), and equals yourdfpy's kinematics."""
    cc = shutil.which("cc") or shutil.which("gcc")
    if cc is None:
        pytest.skip("no C compiler")
    from poecal.outputs import codegen

    path = tmp_path / "c.urdf"
    path.write_text(COLUMN_URDF)
    model = urdf.build_model(urdf.load(path), {"arm": ("base_link", "tool")})
    written = codegen.generate(model, tmp_path / "c", "col")
    header = (tmp_path / "c" / "col_robot.h").read_text()
    assert "#define COL_ARM_N_JOINTS 4" in header
    assert '"column_top_joint", "shoulder_joint"' in (tmp_path / "c" / "col_robot.c").read_text()
    subprocess.run(["make", "-s", "CC=" + cc, "CFLAGS=-O0 -std=c99", "example"], cwd=tmp_path / "c", check=True,
                   capture_output=True)
    q = _leader_postures(5, 4)
    text = "".join("arm " + " ".join(repr(float(v)) for v in row) + "\n" for row in q)
    outp = subprocess.run(["./example", "-"], cwd=tmp_path / "c", input=text, capture_output=True, text=True,
                          check=True).stdout.split("\n")
    ref = _ydf(COLUMN_URDF, tmp_path, "ref.urdf")
    for row, line in zip(q, outp):
        ref.update_cfg(dict(zip(LEADERS, row)))
        T = np.array(line.split()[1:], float).reshape(4, 4)
        np.testing.assert_allclose(T, ref.get_transform("tool", "base_link"), atol=1e-12, rtol=0)
    assert written


def _jvrc_with_mimic_neck(tmp_path: Path) -> Path:
    """A JVRC-1 setup whose neck yaw follows the waist yaw (half its angle plus 0.02 rad)."""
    spec = datasets.robot_spec("jvrc1")
    text = Path(spec.urdf).read_text()
    start = text.index('<joint name="NECK_Y"')
    end = text.index("</joint>", start)
    text = text[:end] + '  <mimic joint="WAIST_Y" multiplier="0.5" offset="0.02"/>\n  ' + text[end:]
    folder = tmp_path / "jvrc_mimic"
    folder.mkdir()
    (folder / "robot.urdf").write_text(text)
    d = {"urdf": "robot.urdf", "left_foot": spec.left_foot, "right_foot": spec.right_foot, "camera": spec.camera,
         "pelvis": spec.pelvis}
    (folder / "robot.json").write_text(json.dumps(d))
    return folder


def test_a_walking_chain_through_a_mimic_joint_calibrates_from_a_log_without_its_column(tmp_path):
    """JVRC-1 with its neck yaw following the waist yaw: the simulated walk keeps the coupling, the joint log
    drops the neck yaw's column, and the calibration from it predicts a held-out walk of the same deformed
    robot far better than nominal; the planner says in one line why it cannot plan for it."""
    folder = _jvrc_with_mimic_neck(tmp_path)
    robot = Robot.load(datasets.robot_spec(str(folder)))
    assert robot.mimic == {"NECK_Y": Mimic("WAIST_Y", 0.5, 0.02)}
    actual = S.random_actual(robot.model, 11)
    gait = S.Gait(duration_s=12.0)
    train = S.simulate(robot, gait, S.Noise.preset("paper"), seed=1, actual=actual)
    held = S.simulate(robot, gait, S.Noise.preset("paper"), seed=2, actual=actual)
    names = robot.joint_names
    k_w, k_n = names.index("WAIST_Y"), names.index("NECK_Y")
    np.testing.assert_allclose(train.truth_q[:, k_n], 0.5 * train.truth_q[:, k_w] + 0.02, atol=1e-12)
    out = tmp_path / "walk"
    S.write(train, out)
    joints = (out / "joints.csv").read_text().splitlines()
    head = joints[0].split(",")
    keep = [i for i, c in enumerate(head) if c != "NECK_Y"]
    (out / "joints.csv").write_text("\n".join(",".join(line.split(",")[i] for i in keep) for line in joints) + "\n")
    res = tmp_path / "cal"
    r = run_cli("calibrate", "--robot", folder, "--joints", out / "joints.csv", "--poses", out / "camera.tum",
                "--out", res, "--no-report")
    assert r.returncode == 0, r.stderr
    params = Robot.load(results.read(res).robot_spec("calibrated")).model.nominal
    nominal = evaluate.walk_errors(held, robot.model.nominal)[0].mean()
    calibrated = evaluate.walk_errors(held, params)[0].mean()
    assert calibrated < 0.5 * nominal, (calibrated, nominal)
    r = run_cli("plan", "--robot", folder, "--duration", "10", "--out", tmp_path / "plan")
    assert one_line_error(r) and "mimic" in r.stderr and "NECK_Y" in r.stderr

