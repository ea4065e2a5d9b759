"""The shipped real iCub walk (datasets/icub_walking) and its robot setup ``--robot icub``: the chains against
yourdfpy on the shipped URDF, the licence notes shipped with the files, and the documented command, which on
these data rightly says the model does not fit (and with --accept-misfit writes its result)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import yourdfpy
from helpers import REPO, one_line_error, run_cli

from poecal import datasets
from poecal.geometry import urdf
from poecal.geometry.robot import Robot

ICUB = REPO / "datasets" / "icub_walking"
COMMAND = ("calibrate", "--robot", "icub", "--joints", ICUB / "joints.csv", "--poses", ICUB / "base.tum",
           "--contacts", "l_foot_force_z_n", "r_foot_force_z_n", "--contact-threshold", "30")


def test_the_icub_setup_matches_yourdfpy_and_ships_its_licences():
    """Sole -> root_link -> vicon_body (identity on root_link) equals yourdfpy's FK of the shipped URDF at the
    log's own configurations and random ones; the data, URDF and wrench licence notes are shipped beside them."""
    robot = Robot.load(datasets.robot_spec("icub"))
    assert robot.spec.camera == "vicon_body" and robot.spec.pelvis == "root_link"
    ref = yourdfpy.URDF.load(str(ICUB / "model.urdf"), load_meshes=False, build_collision_scene_graph=False,
                             load_collision_meshes=False)
    log = np.genfromtxt(ICUB / "joints.csv", delimiter=",", names=True, max_rows=1200)
    rng = np.random.default_rng(3)
    for side, sole in (("left", "l_sole"), ("right", "r_sole")):
        chain = robot.model.chains[side]
        lim = urdf.joint_limits(robot.description, chain.joint_names)
        qs = np.vstack([np.column_stack([log[j][::150] for j in chain.joint_names]),
                        rng.uniform(lim[:, 0], lim[:, 1], (5, chain.n_joints))])
        for q, T in zip(qs, chain.fk(qs)):
            ref.update_cfg(dict(zip(chain.joint_names, q)))
            np.testing.assert_allclose(T, ref.get_transform("root_link", sole), atol=1e-12, rtol=0)
    notes = {p.name: p.read_text(encoding="utf-8") for p in ICUB.iterdir() if p.suffix in ("", ".md", ".txt")
             or p.name.startswith("LICENSE")}
    assert "BSD 3-Clause" in notes["LICENSE.walking-BSD-3"]
    assert "CC BY-SA 4.0" in notes["LICENSE.model-CC-BY-SA-4.0"]
    assert "LGPL-3.0" in notes["PROVENANCE.md"] and "keep this note" in notes["PROVENANCE.md"]


@pytest.mark.slow
def test_the_documented_command_says_the_model_does_not_fit(tmp_path):
    """402 single-support pairs; the walk's noise is 4.7 mrad per mm of rotation to translation (the stated 0.5),
    so the fit is weighted with it; even so the fit needs joint origins moved by a third of a metre: a one-line
    refusal naming the support sole's motion first, that writes nothing, and with --accept-misfit the result with
    the misfit recorded (the residuals 3.5x the stated translation noise at the walk's ratio; 24x at the stated
    ratio) and the sole's motion per phase."""
    out = tmp_path / "icub"
    r = run_cli(*COMMAND, "--out", out, "--no-report")
    assert one_line_error(r) and "contradict the model" in r.stderr and not out.exists(), r.stderr
    assert "194 left / 208 right pairs" in r.stderr
    assert "likely causes: the support sole moved within" in r.stderr
    r = run_cli(*COMMAND, "--out", out, "--no-report", "--accept-misfit")
    assert r.returncode == 0, r.stderr
    text = (out / "summary.json").read_text()
    summary = json.loads(text)
    assert 2 < summary["sigma_scale"] < 6 and "contradict the model" in summary["misfit"]
    assert "\u27e8" not in text and "with sigma_trans_m" in summary["misfit"]  # option marks rendered as keywords
    noise = summary["noise_shape"]
    assert noise["changed"] and 4 < noise["ratio_mrad_per_mm"] < 5.5
    motion = summary["sole_motion"]  # the long stances' soles rolled and twisted far beyond the noise
    assert motion["phases"] == 9 and motion["moved"] >= 6
    assert max(p["turn_mrad"] for p in motion["per_phase"]) > 40
    frame = summary["odometry_frame"]
    assert not frame["applied"] and frame["angle_mrad"] < 100  # the Vicon body is near root_link's frame
    # what is left, against the noise the walk itself shows (0.57 mm, 2.7 mrad per increment): measured 1.23x,
    # 81 % of it in the 6 phases whose sole moved, 2 % steady within a phase (white noise alone: 2 %)
    left = summary["remaining"]
    assert 1.0 < left["over_noise"] < 1.5 and left["looks"] == "increment", left
    assert left["by_cause"][0]["pairs"] > 300 and left["by_cause"][0]["share"] > 0.7, left
    assert left["steady_share"] < 2 * left["noise_steady_share"] + 0.02, left
    # the report says what was found about the inputs, in words (no option marks), with the soles' figure
    assert run_cli("report", out).returncode == 0
    page = (out / "report.html").read_text()
    for words in ("Did the support sole stay put?", "support sole</th><td>moved in", "the walk&#x27;s noise",
                  "odometry&#x27;s frame", "the data contradict the model", "what is left</th><td>residuals"):
        assert words in page, words
    assert "\u27e8" not in page and (out / "sole_motion.svg").is_file()
