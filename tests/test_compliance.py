"""Joint compliance of a walking robot: the torques the support chain holds (against MuJoCo's actuators), the
residual's joint-angle derivatives (against central differences), and the compliances a fit recovers and
cross-validation keeps on a walk whose encoders read ``link + c tau`` (known truth)."""

from dataclasses import replace

import numpy as np
import pytest

from poecal import datasets
from poecal import simulate as S
from poecal.errors import InputError
from poecal.estimation import compiled
from poecal.estimation import compliance as C
from poecal.estimation import solve
from poecal.estimation.pipeline import prepare_logs
from poecal.estimation.problem import Observations
from poecal.geometry import inertia
from poecal.geometry.robot import Robot
from poecal.options import PairOptions
from poecal.walking import data


@pytest.fixture(scope="module")
def talos():
    return Robot.load(datasets.robot_spec("talos"))


def test_the_support_torques_are_mujocos_actuator_torques(talos):
    """4 s of slow walking under physics: in left single support, the torques from the measured sole wrench match
    what MuJoCo's actuators apply to 2 N m rms per joint (the knee holds ~150 N m); quasi-static ones (the URDF's
    masses only) miss the walk's dynamics (by 20-35 N m at the ankle and hip) but hold the knee's load to 20 %."""
    pytest.importorskip("mujoco")
    from poecal.physics import engine, walk

    gait = S.Gait(duration_s=4.0, pattern="straight", single_support_s=0.8, double_support_s=0.4,
                  step_length_m=0.10, jitter=0.0)
    pm = engine.build(talos, talos.model.nominal)
    ref = walk.walk_reference(talos, gait, 1)
    cols = [talos.joint_names.index(j) if j in talos.joint_names else -1 for j in pm.joints]
    q_pm = np.column_stack([ref.q[:, c] if c >= 0 else np.full(ref.time_s.size, pm.hold[i])
                            for i, c in enumerate(cols)])
    traj = engine.run(pm, ref.time_s, q_pm, ref.T_left0, 0.001, None, ref.balance_plan())
    k = np.clip(np.searchsorted(ref.time_s, traj.time_s, side="right") - 1, 0, ref.time_s.size - 1)
    rows = np.flatnonzero(ref.stance[k] == "left")[::20]
    assert rows.size > 50
    chain = talos.model.chains["left"]
    values = {j: traj.q_link[rows, c] for c, j in enumerate(pm.joints)}
    true = traj.torque[rows][:, [pm.joints.index(j) for j in chain.joint_names]]
    measured = inertia.support_torques(talos.description, chain.joint_names, values, talos.spec.left_foot,
                                       rows.size, traj.wrench["left"][rows])
    static = inertia.support_torques(talos.description, chain.joint_names, values, talos.spec.left_foot, rows.size)
    rms = lambda x: np.sqrt((x ** 2).mean(0))  # noqa: E731
    assert rms(measured - true).max() < 2.0
    knee = chain.joint_names.index("leg_left_4_joint")
    assert rms(true)[knee] > 100
    assert rms(static - true)[knee] < 0.2 * rms(true)[knee]


@pytest.mark.parametrize("compile", [False, True])
def test_the_joint_derivatives_are_central_differences(talos, compile):
    chain = talos.model.chains["right"]
    rng = np.random.default_rng(4)
    p = talos.model.nominal + 1e-3 * rng.standard_normal(talos.model.n_params)
    n = chain.n_joints
    qa, qb = rng.uniform(-0.5, 0.5, (4, n)), rng.uniform(-0.5, 0.5, (4, n))
    dg = chain.relative_pose(qa, qb, talos.model.nominal).reshape(-1, 4, 4)
    E, _ = compiled.factors_at(chain, p)
    J_a, J_b = compiled.evaluate_joints(chain, qa, qb, dg, E, compile)
    A = np.tile(np.eye(4), (4, 1, 1))
    J_q = compiled.evaluate_anchored_joints(chain, qb, dg, A, E, compile)
    h = 1e-6
    for i in range(n):
        d = np.zeros(n)
        d[i] = h
        r = lambda a, b: compiled.evaluate_kernel(chain, a, b, dg, E, compile)[0]  # noqa: E731
        ra = lambda b: compiled.evaluate_anchored(chain, b, dg, A, E, compile)[0]  # noqa: E731
        np.testing.assert_allclose(J_a[:, :, i], (r(qa + d, qb) - r(qa - d, qb)) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(J_b[:, :, i], (r(qa, qb + d) - r(qa, qb - d)) / (2 * h), atol=1e-8)
        np.testing.assert_allclose(J_q[:, :, i], (ra(qb + d) - ra(qb - d)) / (2 * h), atol=1e-8)
    assert np.abs(J_a).max() > 0.5


TRUE_C = {"leg_left_4_joint": 1 / 2e4, "leg_right_4_joint": 1 / 2e4, "leg_left_2_joint": 1 / 3e4,
          "leg_right_2_joint": 1 / 3e4}


@pytest.fixture(scope="module")
def compliant_walk(talos):
    """A 10 s kinematic walk of a deformed TALOS, noise-free, anchored per-pose pairs, whose knee and hip-roll
    encoders read ``link + c tau`` (the quasi-static torque; harmonic-drive stiffness 2e4 and 3e4 N m/rad)."""
    sim = S.simulate(talos, S.Gait(duration_s=10.0), S.Noise.preset("none"), 1, S.random_actual(talos.model, 3))
    prep = prepare_logs(talos, sim.joint_log(), sim.pose_log(), PairOptions(strategy="anchored", odometry="pose"))
    tau = C.torques(prep)
    t = prep.walking.pairs
    qa, qb = t.q_a.copy(), t.q_b.copy()
    for foot, chain in talos.model.chains.items():
        m = t.foot == foot
        for i, j in enumerate(chain.joint_names):
            if j in TRUE_C:
                k = t.joint_names.index(j)
                qa[m, k] += TRUE_C[j] * tau[foot][0][:, i]
                qb[m, k] += TRUE_C[j] * tau[foot][1][:, i]
    walking = replace(prep.walking, pairs=t.with_joint_values(qa, qb))
    prep = replace(prep, walking=walking, observations=Observations.from_walking(walking, talos.model))
    return prep, C.torques(prep)


def test_a_fit_with_every_loaded_joint_compliant_recovers_the_stiffnesses(compliant_walk):
    prep, tau = compliant_walk
    loaded = C.candidates(prep, tau)
    assert set(TRUE_C) <= set(loaded)
    rigid = solve.fit(prep.model, prep.observations, solve.Settings())
    res = solve.fit(prep.model, C.observations(prep, loaded, tau), solve.Settings())
    P = prep.model.n_params
    c = dict(zip(loaded, res.params[P:]))
    for j in loaded:
        if j in TRUE_C:
            assert c[j] == pytest.approx(TRUE_C[j], rel=0.05), j
        else:
            assert abs(c[j]) < 0.1 * min(TRUE_C.values()), j
    assert res.sigma_scale < 0.2 * rigid.sigma_scale


def test_auto_keeps_exactly_the_compliant_joints_by_cross_validation(compliant_walk):
    prep, tau = compliant_walk
    kept, scores, note = C.choose(prep, solve.Settings(), tau)
    assert set(kept) == set(TRUE_C) and note is None
    assert scores["all"] < 0.2 * scores["rigid"]


def test_a_rigid_walk_keeps_no_compliance(talos):
    """Paper noise, rigid joints: nothing the compliances explain (none significant, or none that predicts held-out
    phases better)."""
    sim = S.simulate(talos, S.Gait(duration_s=10.0), S.Noise.preset("paper"), 2, S.random_actual(talos.model, 5))
    prep = prepare_logs(talos, sim.joint_log(), sim.pose_log(), PairOptions())
    kept, _, note = C.choose(prep, solve.Settings(), C.torques(prep))
    assert kept == () and note


def test_wrench_files_are_read_by_either_naming_and_bad_ones_are_one_line(tmp_path):
    path = datasets.root() / "icub_walking" / "foot_wrenches.csv"
    w = data.read_wrenches(path)
    assert w.left.shape == (w.time_s.size, 6) and np.median(w.left[:, 2]) > 50
    bad = tmp_path / "w.csv"
    bad.write_text("time,left_fx_n\n0,1\n0.01,2\n")
    with pytest.raises(InputError, match=r"w.csv: no left foot wrench columns; name them left_fx_n"):
        data.read_wrenches(bad)


@pytest.fixture(scope="module")
def icub_walk():
    import warnings

    from poecal.estimation.pipeline import Inputs, prepare

    walk = datasets.root() / "icub_walking"
    inputs = Inputs(robot=datasets.robot_spec("icub"), joints=walk / "joints.csv", poses=walk / "base.tum",
                    pairs=PairOptions(contacts=("l_foot_force_z_n", "r_foot_force_z_n"), contact_threshold=30))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return prepare(inputs), data.read_wrenches(walk / "foot_wrenches.csv")


def test_the_real_walks_wrenches_pass_and_wrong_ones_are_one_line(icub_walk):
    """The iCub's wrenches carry its weight in each foot's stances; the feet swapped, the force pointing down or
    another walk's stamps are each a one-line error naming the fix."""
    prep, w = icub_walk
    C.check_wrenches(prep, w)
    swapped = replace(w, left=w.right, right=w.left)
    with pytest.raises(InputError, match=r"the right foot's columns carry it .*: the feet's columns are swapped"):
        C.check_wrenches(prep, swapped)
    with pytest.raises(InputError, match=r"normal force is -\d+ N .*in the sole's frame \(z up, N\)"):
        C.check_wrenches(prep, replace(w, left=-w.left, right=-w.right))
    with pytest.raises(InputError, match=r"its stamps span .* give this walk's wrenches"):
        C.check_wrenches(prep, replace(w, time_s=w.time_s + 1000.0))


def test_wrenches_without_compliance_or_masses_are_one_line(tmp_path):
    from poecal.estimation.pipeline import Inputs

    walk = datasets.root() / "icub_walking"
    with pytest.raises(InputError, match=r"which compliance='off' and contact='off' turn off: give either auto or "
                                         r"on, or drop wrenches"):
        Inputs(robot=datasets.robot_spec("icub"), joints=walk / "joints.csv", poses=walk / "base.tum",
               compliance="off", contact="off", wrenches=walk / "foot_wrenches.csv")
    # the wrenches still move the soles (contact auto) with the joints rigid
    assert Inputs(robot=datasets.robot_spec("icub"), joints=walk / "joints.csv", poses=walk / "base.tum",
                  compliance="off", wrenches=walk / "foot_wrenches.csv").contact == "auto"
    from helpers import one_line_error, run_cli

    sim = tmp_path / "sim"
    assert run_cli("simulate", "--robot", "dyros_jet", "--duration", 6, "--out", sim).returncode == 0
    out = tmp_path / "out"
    r = run_cli("calibrate", "--robot", "dyros_jet", "--joints", sim / "joints.csv", "--poses", sim / "camera.tum",
                "--wrenches", walk / "foot_wrenches.csv", "--out", out)
    assert one_line_error(r)
    assert "no <inertial> masses, which the compliance needs beside --wrenches" in r.stderr
    assert not out.exists()


def test_the_calibration_stage_returns_the_links_result_and_link_angles(compliant_walk):
    """``fit_compliance`` with ``on``: the links' result alone (the URDF's parameters, their identifiability with
    the compliances eliminated), the compliances with std, and pairs that carry link angles (a rigid fit on them
    is as good as the compliant one)."""
    from poecal.estimation.calibration import fit_compliance

    prep, _ = compliant_walk
    settings = solve.Settings()
    rigid = solve.fit(prep.model, prep.observations, settings)
    on_links, links, comp, replaced = fit_compliance(prep, rigid, settings, "on", None, lambda _m: None)
    assert replaced is rigid and links.params.shape == (prep.model.n_params,)
    assert links.identifiability.names == prep.model.param_names and links.covariance.shape == (prep.model.n_params,) * 2
    assert set(TRUE_C) <= set(comp.joints) and all(s > 0 for s in comp.std)
    k = comp.stiffness()
    assert k["leg_left_4_joint"] == pytest.approx(2e4, rel=0.05)
    again = solve.fit(prep.model, on_links.observations, settings)
    assert again.sigma_scale < 0.2 * rigid.sigma_scale
    auto = fit_compliance(prep, replace(rigid, sigma_scale=1.0), settings, "auto", None, lambda _m: None)
    assert auto[1] is not None and auto[2].joints == () and "nothing left to explain" in auto[2].note
