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


def body_pose(d, body) -> np.ndarray:
    """The 4x4 world pose of a MuJoCo body after ``mj_kinematics``."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = d.xmat[body].reshape(3, 3), d.xpos[body]
    return T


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
        T_sole_camera = np.linalg.inv(body_pose(d, pm.sole_bodies[0])) @ body_pose(d, pm.camera_body)
        qc = np.array([q[pm.joints.index(j)] for j in chain.joint_names])
        np.testing.assert_allclose(T_sole_camera, chain.fk(qc, actual), atol=1e-9)
    urdf_mass = sum(m for m, _ in talos.description.inertials.values())
    assert pm.mass_kg == pytest.approx(urdf_mass) and float(pm.mj.body_mass.sum()) == pytest.approx(urdf_mass, abs=0.01)
    assert set(names) <= set(pm.joints)


def test_frozen_joints_are_welded_at_their_value(talos):
    """The joints a setup freezes are not MuJoCo joints (a servo would let them give under the walk's loads) and
    their bodies sit at the frozen value: with the torso held at 0.1 and -0.2 rad and the head at 0.3 rad the
    camera seen from the sole is poecal's forward kinematics of that setup, to rounding."""
    from dataclasses import replace

    freeze = {"torso_1_joint": 0.1, "torso_2_joint": -0.2, "head_1_joint": 0.0, "head_2_joint": 0.3}
    robot = Robot.load(replace(talos.spec, freeze=freeze))
    actual = S.random_actual(robot.model, 4)
    pm = engine.build(robot, actual)
    assert not set(freeze) & set(pm.joints)
    d = mujoco.MjData(pm.mj)
    chain = robot.model.chains["right"]
    q = np.array([0.1 * (i % 3) - 0.1 if j in chain.joint_names else pm.hold[i] for i, j in enumerate(pm.joints)])
    d.qpos[pm.qpos] = q
    mujoco.mj_kinematics(pm.mj, d)
    T_sole_camera = np.linalg.inv(body_pose(d, pm.sole_bodies[1])) @ body_pose(d, pm.camera_body)
    qc = np.array([q[pm.joints.index(j)] for j in chain.joint_names])
    np.testing.assert_allclose(T_sole_camera, chain.fk(qc, actual), atol=1e-9)


def test_a_robot_without_inertials_or_with_a_bad_stiffness_is_one_line():
    dyros = Robot.load(datasets.robot_spec("dyros_jet"))
    with pytest.raises(InputError, match="no <inertial> masses"):
        engine.build(dyros, dyros.model.nominal)
    for bad in (0.0, -5.0, math.inf, {"leg_left_4_joint": 0.0}):
        with pytest.raises(InputError, match="stiffness"):
            engine.PhysicsOptions(stiffness=bad)
    with pytest.raises(InputError, match="servo_stiffness"):
        engine.PhysicsOptions(servo_stiffness=-1.0)
    for bad in (-0.01, math.nan, "0.02"):
        with pytest.raises(InputError, match="balance_filter_s .* give 0 or more"):
            engine.PhysicsOptions(balance_filter_s=bad)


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


def test_a_fall_is_a_tilt_from_the_planned_base_not_from_the_vertical(talos):
    """A plan may tilt the base on purpose (an excitation turns the support leg's hip: a 15 s TALOS plan tilts
    it by 29.5 degrees, beyond the 0.5 rad that read as a fall, and it kept its feet to the end once the
    fall was measured from the plan). The planned up axis is the support sole's planned pose times the nominal
    chain; checked against yourdfpy's transform of the same joints."""
    yourdfpy = pytest.importorskip("yourdfpy")
    from poecal.walking import motion as motion_mod

    names = talos.joint_names
    t = np.arange(0.0, 1.0, 0.01)
    q = np.zeros((t.size, len(names)))
    q[:, names.index("leg_left_3_joint")] = np.linspace(0.0, -0.6, t.size)  # the support hip pitches
    q[:, names.index("leg_left_1_joint")] = 0.2
    mot = motion_mod.Motion(t, names, q, np.array(["left"] * t.size))
    up = walk.motion_reference(talos, mot).base_pose(talos)[:, :3, 2]
    urdf = yourdfpy.URDF.load(str(talos.spec.urdf), load_meshes=False, build_scene_graph=True)
    for k in (0, 50, 99):
        urdf.update_cfg({**talos.spec.freeze, **dict(zip(names, q[k]))})
        T = urdf.get_transform(talos.spec.pelvis, talos.spec.left_foot)  # the left sole is the world (flat at 0)
        np.testing.assert_allclose(up[k], T[:3, 2], atol=1e-9)
    assert math.degrees(math.acos(up[-1, 2])) > 30.0  # tilted by plan beyond the old vertical limit


def planned_motion(talos, *pelvis_heights_and_durations):
    """A double-support motion of TALOS through the planner's transfers: the pelvis from the planner's standing
    height to each height in turn (m) over its duration (s), both soles on their footprints."""
    from poecal.planning import options as plan_options, postures
    from poecal.walking.motion import Motion

    opts = plan_options.PlanOptions()
    _, neutral, feet = postures.stance_postures(talos, opts)
    T = np.eye(4)
    T[2, 3] = opts.crouch * postures.footprints(talos)[1]
    q, parts = neutral, []
    for z, seconds in pelvis_heights_and_durations:
        T_to = T.copy()
        T_to[2, 3] = z
        parts.append(postures.transfer(talos, feet, q, q, T, T_to, seconds, 100.0))
        q, T = parts[-1][-1], T_to
    q = np.vstack(parts)
    return walk.motion_reference(talos, Motion(np.arange(q.shape[0]) / 100.0, talos.joint_names, q,
                                               np.full(q.shape[0], "double")))


def references(pm, robot, ref):
    names = robot.joint_names
    return np.column_stack([ref.q[:, names.index(j)] if j in names else np.full(ref.time_s.size, pm.hold[i])
                            for i, j in enumerate(pm.joints)])


def test_a_planned_crouch_is_not_a_fall_but_sinking_below_the_plan_is(talos):
    """A fall is the base sinking below its planned height (a plan may lower the pelvis on purpose: a 60 s
    TALOS plan crouches from 0.99 to 0.64 m), not below its starting height: a 25 cm crouch in 3 s with a fall
    threshold of 10 % of the height stands; the same run judged against the starting height falls."""
    ref = planned_motion(talos, (0.75, 3.0))
    assert ref.base_pose(talos)[-1, 2, 3] == pytest.approx(0.75, abs=1e-3)
    pm = engine.build(talos, talos.model.nominal, engine.PhysicsOptions(min_height_share=0.9))
    q = references(pm, talos, ref)
    traj = engine.run(pm, ref.time_s, q, ref.T_left0, 0.01, None, ref.balance_plan(), ref.base_pose(talos))
    assert traj.T_base[-1, 2, 3] == pytest.approx(0.75, abs=0.01)  # crouched as planned
    with pytest.raises(engine.FallError, match=r"where the plan has 0\.99 m"):
        engine.run(pm, ref.time_s, q, ref.T_left0, 0.01, None, ref.balance_plan(), None)


def test_the_servo_targets_stay_inside_the_joint_ranges(talos):
    """Each servo's target is kept inside its joint's range by TARGET_MARGIN_RAD (a balance correction once
    drove a plan's swing hip into the URDF limit), and a joint held at 0 is held inside its range (0 is an end
    of TALOS's arm_right_2_joint's range: held there, gravity kept the joint against its limit)."""
    pm = engine.build(talos, talos.model.nominal)
    m = pm.mj
    jids = [mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, n) for n in pm.joints]
    lo, hi = m.jnt_range[jids].T
    limited = m.jnt_limited[jids].astype(bool)
    assert limited.sum() >= 12 and np.all(m.actuator_ctrllimited[limited])
    np.testing.assert_allclose(m.actuator_ctrlrange[limited], np.c_[lo, hi][limited]
                               + [engine.TARGET_MARGIN_RAD, -engine.TARGET_MARGIN_RAD])
    arm = pm.joints.index("arm_right_2_joint")
    assert hi[arm] == 0.0 and pm.hold[arm] == pytest.approx(-engine.TARGET_MARGIN_RAD)
    assert np.all((pm.hold >= lo) & (pm.hold <= hi) | ~limited)


def test_the_balance_controller_does_not_chatter_at_its_control_rate(talos):
    """The servos follow the reference at every physics step with the balance correction low-passed
    (``balance_filter_s``): unfiltered, the correction's loop gain at the 5 ms control period (the servos carry
    a shift out within it) alternated its sign every period, a 100 Hz ripple of the centre of pressure. On a
    fast double-support transfer of TALOS: the ripple (the centre of pressure minus its 10 ms mean, 1 ms
    samples) below 5 mm and below 0.75x the unfiltered controller's."""
    from scipy.ndimage import uniform_filter1d

    ref = planned_motion(talos, (0.85, 0.6), (0.91, 0.6))
    ripple = []
    for f in (engine.PhysicsOptions().balance_filter_s, 0.0):
        pm = engine.build(talos, talos.model.nominal, engine.PhysicsOptions(balance_filter_s=f))
        traj = engine.run(pm, ref.time_s, references(pm, talos, ref), ref.T_left0, pm.options.timestep_s, None,
                          ref.balance_plan(), ref.base_pose(talos))
        w = traj.wrench["left"]
        cop = -w[:, 4] / w[:, 2]
        ripple.append(float(np.sqrt(np.mean((cop - uniform_filter1d(cop, 10)) ** 2))))
    assert ripple[0] < 0.005 and ripple[0] < 0.75 * ripple[1], ripple


def test_a_robot_the_physics_options_cannot_hold_up_is_not_blamed_on_the_motion(talos):
    """With a 10 ms time step and no rotor inertia TALOS's servos cannot hold it up while it stands before the
    motion: the error says so, not that the motion is one it cannot execute."""
    pm = engine.build(talos, talos.model.nominal, engine.PhysicsOptions(timestep_s=0.01, armature_kgm2=0.0))
    with pytest.raises(engine.FallError, match=r"fell while it stood still on both feet before the motion .*a "
                                               r"time step of 0.01 s too long") as e:
        standing(pm, talos, 0.5)
    assert "\n" not in str(e.value) and "not one it can execute" not in str(e.value)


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


def test_the_centre_of_mass_keeps_pace_with_a_reference_that_moves_on():
    """A ZMP reference moving at a walk's 0.2 m/s for 60 s: the preview-controlled centre of mass follows it at
    the same speed (its preview gains sum to the feedback's position gain to 1e-5). Cut at 1.6 s they summed to
    0.990 of it: the path fell 1 % behind, 96 mm in a 60 s straight TALOS walk, and the robot fell at 42 s."""
    dt = 0.005
    t = np.arange(0.0, 60.0, dt)
    ref = np.c_[0.2 * t, 0.05 * np.sign(np.sin(np.pi * t / 0.8))]  # forward, and side to side each step
    g = preview.preview_gains(dt, 0.87)
    assert abs(g.f.sum() / g.K[0] - 1.0) < 1e-5
    com, zmp = preview.com_path(ref, dt, 0.87)
    late = slice(int(50 / dt), int(58 / dt))
    assert abs(np.mean(com[late, 0] - ref[late, 0])) < 1e-3  # no lag growing with the distance walked
    assert abs(np.mean(zmp[late, 0] - ref[late, 0])) < 1e-3
    cut = preview.com_path(ref, dt, 0.87, horizon_s=1.6)[0]
    assert np.mean(ref[late, 0] - cut[late, 0]) > 0.05  # the fixed 1.6 s horizon lags by more than 5 cm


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


@pytest.fixture(scope="module")
def physics_walk(tmp_path_factory):
    """``poecal simulate --engine mujoco``: 5 s of the default circle walk of a deformed TALOS."""
    from helpers import run_cli

    out = tmp_path_factory.mktemp("physics") / "walk"
    r = run_cli("simulate", "--robot", "talos", "--engine", "mujoco", "--duration", 5, "--actual", "random",
                "--out", out)
    assert r.returncode == 0, r.stderr
    return out, r


def test_simulate_under_physics_writes_what_poecal_reads_and_what_physics_did(physics_walk):
    """The same files as the kinematic simulator plus the foot wrenches and the per-phase account; meta.json
    records the engine and every physics setting; the floor carries the robot's weight on average."""
    import json

    import pandas as pd

    out, r = physics_walk
    for name in ("joints.csv", "camera.tum", "nominal.urdf", "actual.urdf", "true_parameters.parquet",
                 "meta.json", "foot_wrenches.csv", "physics_phases.parquet", "manifest.json"):
        assert (out / name).is_file(), name
    meta = json.loads((out / "meta.json").read_text())
    assert meta["engine"] == "mujoco"
    assert meta["physics"]["options"] == json.loads(json.dumps(engine.PhysicsOptions().to_json()))
    assert meta["physics"]["mujoco_version"] == mujoco.__version__ and len(meta["physics"]["contact_solref"]) == 2
    wrenches = pd.read_csv(out / "foot_wrenches.csv")
    weight = meta["physics"]["mass_kg"] * 9.81
    assert (wrenches.left_fz_n + wrenches.right_fz_n).mean() == pytest.approx(weight, rel=0.03)
    joints = pd.read_csv(out / "joints.csv")
    np.testing.assert_allclose(joints[walk.CONTACT_COLUMNS[0]].to_numpy(), wrenches.left_fz_n.to_numpy())
    phases = pd.read_parquet(out / "physics_phases.parquet")
    assert len(phases) >= 5 and set(phases.foot) == {"left", "right"}
    assert "support sole slip median" in r.stdout
    # an elliptic cone, its friction harder than the normal contact: a loaded sole does not creep (MuJoCo's
    # default pyramidal cone: 15 mrad of yaw and 2.6 mm per stance of a deformed TALOS's circle)
    assert np.median(phases.yaw_mrad) < 4.0 and np.median(phases.slip_mm) < 2.0
    assert meta["physics"]["contact_friction_cone"] == "elliptic"


def test_calibrate_on_a_physics_walk_says_the_soles_moved_beyond_the_model(physics_walk, tmp_path):
    """The soles of a physics walk roll by tens of mrad within a stance (MuJoCo's soft contact, the balance
    controller): the paper's model cannot explain that, and the default ``poecal calibrate`` says so in one line
    and writes nothing; with ``--accept-misfit`` it keeps the result."""
    from helpers import one_line_error, run_cli

    out, _ = physics_walk
    tilt = np.median(__import__("pandas").read_parquet(out / "physics_phases.parquet").tilt_mrad)
    assert tilt > 5.0  # far beyond the paper's noise (0.06 mrad per increment)
    setup = ["--urdf", out / "nominal.urdf", "--left-foot", "left_sole_link", "--right-foot", "right_sole_link",
             "--camera", "rgbd_rgb_optical_frame", "--pelvis", "base_link", "--freeze", "torso_1_joint=0",
             "torso_2_joint=0", "head_1_joint=0", "head_2_joint=0", "--joints", out / "joints.csv",
             "--poses", out / "camera.tum", "--no-report"]
    r = run_cli("calibrate", *setup, "--out", tmp_path / "cal")
    assert one_line_error(r) and "contradict the model" in r.stderr, r.stderr
    assert "the support sole moved within" in r.stderr  # the cause found on the data, named first
    assert not (tmp_path / "cal").exists()
    r = run_cli("calibrate", *setup, "--out", tmp_path / "kept", "--accept-misfit")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "kept" / "calibrated.urdf").is_file()
    # every phase whose sole truly turned by more than 10 mrad or shifted by more than 2 mm over the frames the
    # calibration uses (seen through the actual chain, the truth of the simulation) is named, and no other
    import json

    from poecal.estimation import calibration
    from poecal.estimation.pipeline import Inputs, prepare
    from poecal.geometry.robot import RobotSpec

    meta = json.loads((out / "meta.json").read_text())
    spec = RobotSpec.from_json({**meta["robot"], "urdf": str(out / "actual.urdf")}, "meta.json")
    truth = calibration.walk_sole_motion(prepare(Inputs(spec, out / "joints.csv", out / "camera.tum")), None)
    kept = json.loads((tmp_path / "kept" / "summary.json").read_text())
    assert kept["contact"]["kept"] is False and kept["contact"]["note"] == "no wrenches given"  # fixed soles
    found = kept["sole_motion"]["per_phase"]

    def named(m):
        return any(f["moved"] and f["t_start_s"] < m.t_end_s and f["t_end_s"] > m.t_start_s for f in found)

    big = [m for m in truth if m.turn_mrad > 10 or m.shift_mm > 2]
    still = [m for m in truth if m.turn_mrad < 2 and m.shift_mm < 1]
    assert len(big) >= 3 and sum(map(named, big)) >= 0.9 * len(big), (truth, found)
    assert sum(map(named, still)) <= 0.05 * max(len(still), 1), (truth, found)


def test_bad_physics_input_is_one_line_and_leaves_out_as_it_was(tmp_path):
    from helpers import one_line_error, run_cli

    out = tmp_path / "sim"
    assert run_cli("simulate", "--robot", "talos", "--duration", 2, "--actual", "random", "--out", out).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    base = ["simulate", "--robot", "talos", "--engine", "mujoco", "--duration", 2, "--actual", "random", "--out", out]
    for extra, said in ((["--stiffness", "0"], "--stiffness"), (["--stiffness", "leg_left_4_joint=-3"], "--stiffness"),
                        (["--stiffness", "leg_left_44_joint=2e4"], "no such joint"),
                        (["--stiffness", "nan"], "--stiffness"),
                        (["--change-at", "1", "--change", "leg_left_4_joint.vx=0.001"], "--change-at"),
                        (["--servo-stiffness", "0.3"], "fell while it stood still on both feet before the motion")):
        r = run_cli(*base, *extra)
        assert one_line_error(r) and said in r.stderr, (extra, r.stderr)
        assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    r = run_cli("simulate", "--robot", "dyros_jet", "--engine", "mujoco", "--duration", 2, "--out", out)
    assert one_line_error(r) and "no <inertial> masses" in r.stderr, r.stderr
    r = run_cli(*base, "--servo-damping", "-1")
    assert r.returncode == 2 and "--servo-damping" in r.stderr


def test_the_planned_soles_of_a_motion_are_the_gaits_own(talos):
    """A planned motion's soles, chained by the nominal kinematics from its joint angles and support labels (what
    the balance controller follows when it executes a ``poecal plan`` motion), are the soles the gait planned."""
    ref = walk.walk_reference(talos, SLOW, 1)
    Tl, Tr = walk.planned_soles(talos, ref.q, ref.stance)
    origin = np.linalg.inv(ref.T_left[0])
    for mine, planned in ((Tl, ref.T_left), (Tr, ref.T_right)):
        np.testing.assert_allclose(mine, origin @ planned, atol=1e-6)



def test_the_balance_controllers_step_is_damped_least_squares_and_bounded():
    """Against the SVD form ``V diag(s / (s^2 + l^2)) U^T e`` on random legs' Jacobians, one nearly singular (a
    straight knee): the Newton step where conditioned, bounded where not, and never beyond the per-step cap."""
    from poecal.physics import engine

    rng = np.random.default_rng(0)
    for k in range(20):
        J = rng.normal(0, 0.3, (6, 6))
        if k % 2:  # a straight knee: one direction all but lost
            U, s, Vt = np.linalg.svd(J)
            s[-1] = 1e-7
            J = U @ np.diag(s) @ Vt
        e = rng.normal(0, 0.01, 6)
        U, s, Vt = np.linalg.svd(J)
        ref = Vt.T @ (s / (s ** 2 + engine.IK_DAMPING ** 2) * (U.T @ e))
        top = np.abs(ref).max()
        ref = ref * min(1.0, engine.IK_MAX_STEP_RAD / top)
        np.testing.assert_allclose(engine.damped_step(J, e), ref, rtol=1e-9, atol=1e-15)
        assert np.abs(engine.damped_step(J, e)).max() <= engine.IK_MAX_STEP_RAD + 1e-12
    J = np.eye(6) * 0.5
    np.testing.assert_allclose(engine.damped_step(J, np.full(6, 1e-3)), np.linalg.solve(J, np.full(6, 1e-3)), rtol=1e-3)


@pytest.mark.parametrize("name", ["talos", "g1"])
def test_the_planners_joint_torques_are_mujocos_inverse_dynamics_of_the_support_leg(name):
    """The torques the planner bounds (``inertia.joint_torques_function``: the rigid bodies' point masses with
    their accelerations, the robot on its left sole) against MuJoCo's inverse dynamics of its own import with
    the sole held still, at random postures within the middle of the ranges, speeds (1 rad/s) and accelerations
    (4 rad/s^2, std): at rest equal to 0.1 % (under the one gravity poecal sets in MuJoCo), moving within 10 % (the
    bodies' own rotational inertia the planner leaves out; measured 2-9 %) where the inertial part is as large."""
    from poecal.geometry import inertia

    robot = Robot.load(datasets.robot_spec(name))
    pm = engine.build(robot, robot.model.nominal, engine.PhysicsOptions(armature_kgm2=0.0))
    m = pm.mj
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    m.dof_damping[:] = 0.0
    m.dof_frictionloss[:] = 0.0
    d = mujoco.MjData(m)
    names = tuple(robot.joint_names)
    legs = tuple(j for j in names if any(j in robot.legs.chains[s].joint_names for s in ("left", "right")))
    f = inertia.joint_torques_function(robot.description, robot.spec.left_foot, names, legs,
                                       tuple(sorted(robot.spec.freeze.items())))
    lim = robot.limits(list(names))
    rng = np.random.default_rng(1)
    foot, nv = pm.sole_bodies[0], m.nv
    jp, jr, jp2, jr2 = (np.zeros((3, nv)) for _ in range(4))
    dof = {j: int(pm.dof[pm.joints.index(j)]) for j in names}

    def support_torques(v, a):  # MuJoCo's joint torques with the floor's wrench on the sole, the sole still
        d.qvel[:] = v
        d.qacc[:] = a
        mujoco.mj_inverse(m, d)
        h = d.qfrc_inverse.copy()
        w = np.linalg.solve(J[:, :6].T, h[:6])  # the wrench on the sole that holds the base
        return np.array([(h - J.T @ w)[dof[j]] for j in legs])

    for _ in range(3):
        q = rng.uniform(0.7 * lim[:, 0] + 0.3 * lim[:, 1], 0.3 * lim[:, 0] + 0.7 * lim[:, 1])
        qd, qdd = rng.normal(0.0, 1.0, len(names)), rng.normal(0.0, 4.0, len(names))
        engine.place(pm, d, np.array([q[names.index(j)] if j in names else pm.hold[i]
                                      for i, j in enumerate(pm.joints)]), np.eye(4))
        v, a = np.zeros(nv), np.zeros(nv)
        for j in names:
            v[dof[j]], a[dof[j]] = qd[names.index(j)], qdd[names.index(j)]
        mujoco.mj_forward(m, d)
        mujoco.mj_jacBody(m, d, jp, jr, foot)
        J = np.vstack([jp, jr])
        v[:6] = np.linalg.solve(J[:, :6], -J[:, 6:] @ v[6:])  # the base moves so that the sole stays still
        h_s = 1e-6  # ... and does not accelerate: J a + (dJ/dt) v = 0, dJ/dt by a step along v
        d2 = mujoco.MjData(m)
        d2.qpos[:] = d.qpos
        mujoco.mj_integratePos(m, d2.qpos, v, h_s)
        mujoco.mj_forward(m, d2)
        mujoco.mj_jacBody(m, d2, jp2, jr2, foot)
        a[:6] = np.linalg.solve(J[:, :6], -J[:, 6:] @ a[6:] - (np.vstack([jp2, jr2]) - J) @ v / h_s)
        moving, rest = support_torques(v, a), support_torques(np.zeros(nv), np.zeros(nv))
        got_moving = np.asarray(f(q, qd, qdd)).ravel()
        got_rest = np.asarray(f(q, np.zeros_like(q), np.zeros_like(q))).ravel()
        assert np.allclose(m.opt.gravity, [0.0, 0.0, -inertia.GRAVITY_M_S2], rtol=0, atol=0)  # one gravity for both
        np.testing.assert_allclose(got_rest, rest, rtol=0, atol=1e-3 * np.abs(rest).max())
        assert np.linalg.norm(got_moving - moving) < 0.1 * np.linalg.norm(moving)
        assert np.linalg.norm(got_moving - moving) < 0.25 * np.linalg.norm(moving - rest)  # the inertial part seen


def test_the_servos_torque_stops_at_the_urdf_effort_and_a_fall_names_the_joints(talos):
    """MuJoCo's URDF import holds each joint's torque within its ``<limit effort>``; the trajectory records the
    torque as applied, and a robot whose knees cannot carry it (their efforts cut to 30 N m) falls with the
    knees named in the one line."""
    pm = engine.build(talos, talos.model.nominal)
    knees = [pm.joints.index(j) for j in ("leg_left_4_joint", "leg_right_4_joint")]
    jnt = pm.mj.dof_jntid[pm.dof]
    assert np.all(pm.mj.jnt_actfrclimited[jnt[knees]]) and np.all(pm.mj.jnt_actfrcrange[jnt[knees], 1] == 300.0)
    pm.mj.jnt_actfrcrange[jnt[knees]] = [-30.0, 30.0]
    with pytest.raises(engine.FallError, match=r"leg_left_4_joint \(30 N m\), .*leg_right_4_joint \(30 N m\) at "
                                               r"their URDF effort") as e:
        standing(pm, talos, 3.0)
    assert "\n" not in str(e.value)
