"""The physics engine (MuJoCo, the ``[physics]`` extra): the model is MuJoCo's import of the actual URDF (checked
against poecal's own kinematics of the actual model), the soles carry the robot's weight, a compliant
transmission's encoder reads ``q_link + tau / k``, a fall is one line naming its time, and the ZMP preview
control's path keeps its ZMP on the reference."""

import math

import numpy as np
import pytest

from poecal import datasets
from poecal import simulate as S
from poecal.errors import InputError
from poecal.geometry.robot import Robot

mujoco = pytest.importorskip("mujoco")  # in the physics extra; .ci/run installs it

from poecal.physics import engine, preview, walk  # noqa: E402

SLOW = S.Gait(duration_s=4.0, pattern="straight", single_support_s=0.8, double_support_s=0.4, step_length_m=0.10,
              jitter=0.0)


@pytest.fixture(scope="module")
def talos():
    return Robot.load(datasets.robot_spec("talos"))


def standing(pm, robot, seconds: float, q=None):
    """A constant reference: the walk's first posture, held for ``seconds``."""
    ref = walk.walk_reference(robot, replace_duration(SLOW, 1.0), 1)
    names = robot.joint_names
    q0 = np.array([ref.q[0, names.index(j)] if j in names else pm.hold[i] for i, j in enumerate(pm.joints)])
    t = np.array([0.0, seconds])
    return engine.run(pm, t, np.vstack([q0, q0]), ref.T_left0, pm.options.timestep_s), q0


def replace_duration(gait, seconds):
    from dataclasses import replace

    return replace(gait, duration_s=seconds)


def test_the_model_is_mujocos_import_of_the_actual_urdf(talos):
    """The camera seen from the left sole in MuJoCo's model of the deformed robot is poecal's forward kinematics
    of the actual parameters (the truth written to actual.urdf), to rounding; the masses are the URDF's."""
    actual = S.random_actual(talos.model, 3)
    pm = engine.build(talos, actual)
    d = mujoco.MjData(pm.mj)
    rng = np.random.default_rng(0)
    names = talos.joint_names
    chain = talos.model.chains["left"]
    for _ in range(3):
        q = pm.hold + np.array([rng.uniform(-0.3, 0.3) if j in chain.joint_names else 0.0 for j in pm.joints])
        d.qpos[pm.qpos] = q
        mujoco.mj_kinematics(pm.mj, d)

        def pose(body):
            T = np.eye(4)
            T[:3, :3], T[:3, 3] = d.xmat[body].reshape(3, 3), d.xpos[body]
            return T

        T_sole_camera = np.linalg.inv(pose(pm.sole_bodies[0])) @ pose(pm.camera_body)
        qc = np.array([q[pm.joints.index(j)] for j in chain.joint_names])
        np.testing.assert_allclose(T_sole_camera, chain.fk(qc, actual), atol=1e-9)
    urdf_mass = sum(m for m, _ in talos.description.inertials.values())
    assert pm.mass_kg == pytest.approx(urdf_mass) and float(pm.mj.body_mass.sum()) == pytest.approx(urdf_mass, abs=0.01)
    assert set(names) <= set(pm.joints)


def test_a_robot_without_inertials_or_with_a_bad_stiffness_is_one_line():
    dyros = Robot.load(datasets.robot_spec("dyros_jet"))
    with pytest.raises(InputError, match="no <inertial> masses"):
        engine.build(dyros, dyros.model.nominal)
    for bad in (0.0, -5.0, math.inf, {"leg_left_4_joint": 0.0}):
        with pytest.raises(InputError, match="stiffness"):
            engine.PhysicsOptions(stiffness=bad)
    with pytest.raises(InputError, match="servo_stiffness"):
        engine.PhysicsOptions(servo_stiffness=-1.0)


def test_without_mujoco_the_error_names_the_extra(monkeypatch):
    import sys

    monkeypatch.setitem(sys.modules, "mujoco", None)
    with pytest.raises(InputError, match=r"poecal\[physics\]"):
        engine.require_mujoco()


def test_standing_the_soles_carry_the_weight_and_stay_put(talos):
    pm = engine.build(talos, talos.model.nominal)
    traj, _ = standing(pm, talos, 1.5)
    weight = pm.mass_kg * 9.81
    total = traj.wrench["left"][:, 2] + traj.wrench["right"][:, 2]
    assert np.abs(total[-200:] / weight - 1).max() < 0.02  # at rest: the floor carries the robot
    for side in ("left", "right"):
        moved = np.linalg.norm(traj.T_sole[side][:, :3, 3] - traj.T_sole[side][0, :3, 3], axis=1)
        assert moved.max() < 2e-3


def test_a_compliant_transmission_reads_the_link_plus_tau_over_k(talos):
    """Encoders on the motor side: ``q_enc = q_link + tau / k`` exactly; at rest the servo holds the motor side
    at the reference up to ``tau / kp`` (the link deflects by ``tau / kp + tau / k``)."""
    k = 2.0e4
    pm = engine.build(talos, talos.model.nominal, engine.PhysicsOptions(stiffness=k))
    traj, q0 = standing(pm, talos, 1.5)
    np.testing.assert_allclose(traj.q_encoder - traj.q_link, traj.torque / k, atol=1e-15)
    kp = pm.options.servo_stiffness * pm.mass_kg * 9.81 * pm.leg_height_m
    knee = pm.joints.index("leg_left_4_joint")
    tau = traj.torque[-1, knee]
    assert abs(tau) > 20.0  # the knee carries load
    assert q0[knee] - traj.q_encoder[-1, knee] == pytest.approx(tau / kp, rel=0.05)
    assert q0[knee] - traj.q_link[-1, knee] == pytest.approx(tau / kp + tau / k, rel=0.05)


def test_a_motion_the_robot_cannot_follow_is_a_fall_naming_its_time(talos):
    pm = engine.build(talos, talos.model.nominal)
    ref = walk.walk_reference(talos, replace_duration(SLOW, 1.0), 1)
    names = talos.joint_names
    t = np.linspace(0.0, 2.0, 401)
    q = np.array([[ref.q[0, names.index(j)] if j in names else pm.hold[i] for i, j in enumerate(pm.joints)]] * t.size)
    hip = pm.joints.index("leg_left_3_joint")  # the left hip pitches 1 rad forward in half a second
    q[:, hip] += np.clip(t - 0.5, 0.0, 0.5) * 2.0
    q[:, pm.joints.index("leg_right_3_joint")] += np.clip(t - 0.5, 0.0, 0.5) * 2.0
    with pytest.raises(engine.FallError, match=r"the robot fell at t = [0-9.]+ s") as e:
        engine.run(pm, t, q, ref.T_left0, 0.01)
    assert "\n" not in str(e.value)


def test_the_preview_controlled_path_keeps_the_zmp_on_the_reference(talos):
    ref = walk.walk_reference(talos, SLOW, 1)
    zmp_ref = preview.zmp_reference(
        *[np.asarray(x) for x in (ref.stance,)],
        *[np.asarray(x) for x in _soles_xy(talos, ref)])
    steady = slice(int(0.5 / walk.REFERENCE_DT_S), -int(0.5 / walk.REFERENCE_DT_S))
    assert np.abs(ref.zmp - zmp_ref)[steady].max() < 0.02  # within 2 cm of the planned ZMP
    assert np.abs(np.diff(ref.com, axis=0)).max() < 0.01  # a smooth path (5 ms samples)


def _soles_xy(robot, ref):
    legs = robot.legs.chains
    T0l, T0r = (legs[s].fk(np.zeros(legs[s].n_joints)) for s in ("left", "right"))
    gait = ref.gait
    _, Tl, Tr, _, _, _ = S.gait_poses(gait, ref.time_s, gait.pelvis_height_m, float(T0l[1, 3] - T0r[1, 3]),
                                      S.step_factors(gait, 1))
    return Tl[:, :2, 3], Tr[:, :2, 3]


def test_a_slow_walk_of_the_nominal_robot_keeps_its_feet_and_is_measured(talos):
    """4 s of slow straight walking under physics: no fall, the per-phase account of slip and tilt, the contact
    forces as joint-log columns that detect the support, and the walking pipeline pairs it."""
    from poecal.estimation.pipeline import prepare_logs
    from poecal.options import PairOptions

    sim = walk.simulate_physics(talos, SLOW, S.Noise.preset("paper"), 1, talos.model.nominal)
    assert sim.engine == "mujoco" and sim.physics["phases"] >= 3
    phases = sim.tables["physics_phases.parquet"]
    assert np.all(phases["slip_mm"] >= 0) and np.all(phases["tilt_mrad"] >= 0)
    log = sim.joint_log()
    weight = sim.physics["mass_kg"] * 9.81
    total = log.signals[walk.CONTACT_COLUMNS[0]] + log.signals[walk.CONTACT_COLUMNS[1]]
    assert np.median(total) == pytest.approx(weight, rel=0.1)
    prep = prepare_logs(talos, log, sim.pose_log(), PairOptions(contacts=walk.CONTACT_COLUMNS,
                                                                contact_threshold=0.8 * weight))
    c = prep.walking.summary["pairs"]
    assert c["left"] > 5 and c["right"] > 5
