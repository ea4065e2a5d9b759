"""ROS 2 bags (sqlite3 and MCAP) written with rosbags' own writer, read back through poecal.walking.rosbag."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from poecal.walking import rosbag
from poecal.walking.rosbag import BagSource
from poecal.errors import InputError

rosbags = pytest.importorskip("rosbags")  # in the test extra; always installed by .ci/run
from rosbags.rosbag2 import StoragePlugin, Writer  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

TS = get_typestore(Stores.ROS2_HUMBLE)
T = TS.types


def header(t):
    return T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=int(t), nanosec=int(round((t % 1) * 1e9))),
                                    frame_id="")


def pose_msg(p, q):
    return T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2]),
                                       orientation=T["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]))


def write_bag(path, plugin, odometry=False, drop_joint_every=0):
    rng = np.random.default_rng(0)
    t_j = 100.0 + np.arange(40) * 0.005
    q = rng.normal(size=(40, 2))
    t_c = 100.0 + np.arange(6) * 1 / 30
    pos = rng.normal(size=(6, 3))
    quat = Rotation.random(6, random_state=2).as_quat()
    pose_type = "nav_msgs/msg/Odometry" if odometry else "geometry_msgs/msg/PoseStamped"
    with Writer(path, version=9, storage_plugin=plugin) as w:
        cj = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
        cp = w.add_connection("/vo/pose", pose_type, typestore=TS)
        for k, (t, qq) in enumerate(zip(t_j, q)):
            names = ["knee", "hip", "wrist"] if not (drop_joint_every and k % drop_joint_every == 0) else ["wrist"]
            msg = T["sensor_msgs/msg/JointState"](header=header(t), name=names,
                                                  position=np.r_[qq, 0.0][: len(names)] if len(names) == 3
                                                  else np.array([0.0]),
                                                  velocity=np.array([], float), effort=np.array([], float))
            w.write(cj, int(t * 1e9) + 1000, TS.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
        for t, p, qq in zip(t_c, pos, quat):
            if odometry:
                zero = T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)
                msg = T[pose_type](header=header(t), child_frame_id="camera",
                                   pose=T["geometry_msgs/msg/PoseWithCovariance"](pose=pose_msg(p, qq),
                                                                                 covariance=np.zeros(36)),
                                   twist=T["geometry_msgs/msg/TwistWithCovariance"](
                                       twist=T["geometry_msgs/msg/Twist"](linear=zero, angular=zero),
                                       covariance=np.zeros(36)))
            else:
                msg = T[pose_type](header=header(t), pose=pose_msg(p, qq))
            w.write(cp, int(t * 1e9) + 2000, TS.serialize_cdr(msg, pose_type))
    return t_j, q, t_c, pos, quat


@pytest.mark.parametrize("plugin", [StoragePlugin.SQLITE3, StoragePlugin.MCAP], ids=["sqlite3", "mcap"])
@pytest.mark.parametrize("odometry", [False, True], ids=["PoseStamped", "Odometry"])
def test_read_rosbag(tmp_path, plugin, odometry):
    t_j, q, t_c, pos, quat = write_bag(tmp_path / "bag", plugin, odometry)
    walk = rosbag.read(BagSource(tmp_path / "bag", "/joint_states", "/vo/pose"), ["hip", "knee"])
    joints, poses = walk.joints, walk.poses
    np.testing.assert_allclose(joints.time_s, t_j, atol=1e-9)  # header stamps, not the bag's receive time
    np.testing.assert_array_equal(joints.q, q[:, ::-1])
    np.testing.assert_allclose(poses.time_s, t_c, atol=1e-9)
    np.testing.assert_allclose(poses.T_world_camera[:, :3, 3], pos, atol=0)
    np.testing.assert_allclose(poses.T_world_camera[:, :3, :3], Rotation.from_quat(quat).as_matrix(), atol=1e-15)


def test_rosbag_errors(tmp_path):
    write_bag(tmp_path / "bag", StoragePlugin.SQLITE3, drop_joint_every=2)
    walk = rosbag.read(BagSource(tmp_path / "bag"), ["hip", "knee"])
    assert walk.joints.time_s.size == 20  # messages without the chain joints are skipped, and counted
    assert walk.report["joint_topic"]["skipped_missing_joints"] == 20
    with pytest.raises(InputError, match=r"no topic '/odom' for the poses; the bag has /joint_states \(JointState\), "
                                         r"/vo/pose \(PoseStamped\)"):
        rosbag.read(BagSource(tmp_path / "bag", pose_topic="/odom"), ["hip"])
    with pytest.raises(InputError, match="is sensor_msgs/msg/JointState, expected one of geometry_msgs"):
        rosbag.read(BagSource(tmp_path / "bag", pose_topic="/joint_states"), ["hip"])
    with pytest.raises(InputError, match=r"joint\(s\) \['ankle'\] never appear on '/joint_states'"):
        rosbag.read(BagSource(tmp_path / "bag"), ["ankle"])
    with pytest.raises(InputError, match="bag not found"):
        rosbag.read(BagSource(tmp_path / "nobag"), ["hip"])


@pytest.mark.parametrize("pose_type", ["PoseStamped", "Odometry", "TFMessage"])
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_a_simulated_walk_round_trips_through_every_bag_kind(dyros, tmp_path, pose_type, storage):
    """poecal's bag writer (rosbags' Writer underneath) and reader: the same logs back, at ROS-epoch stamps."""
    from poecal import simulate as S

    sim = S.simulate(dyros, S.Gait(duration_s=3.0), S.Noise.preset("paper"), seed=2)
    rosbag.write(tmp_path / "b", sim.joint_log(), sim.pose_log(), pose_type=pose_type, storage=storage,
                 stamp_offset_s=1.7e9)
    frames = ("odom", "camera") if pose_type == "TFMessage" else None
    walk = rosbag.read(BagSource(tmp_path / "b", pose_frames=frames), dyros.joint_names)
    np.testing.assert_allclose(walk.joints.time_s - 1.7e9, sim.joint_time_s, atol=1e-6)  # ns stamps at 1.7e9 s
    np.testing.assert_allclose(walk.joints.q, sim.joint_q, atol=0)
    np.testing.assert_allclose(walk.poses.T_world_camera, sim.T_world_camera, atol=1e-12)
    assert walk.report["pose_topic"]["type"].endswith(pose_type) and walk.report["joint_topic"]["used"] == 601


def test_more_bad_bags(tmp_path):
    from rosbags.rosbag2 import Writer

    with Writer(tmp_path / "empty", version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cj = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
        w.add_connection("/vo/pose", "geometry_msgs/msg/PoseStamped", typestore=TS)
        for k in range(10):
            msg = T["sensor_msgs/msg/JointState"](header=header(100 + k * 0.01), name=["hip"],
                                                  position=np.array([0.1 * k]), velocity=np.array([], float),
                                                  effort=np.array([], float))
            w.write(cj, int((100 + k * 0.01) * 1e9), TS.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
    with pytest.raises(InputError, match="no message on '/vo/pose'"):
        rosbag.read(BagSource(tmp_path / "empty"), ["hip"])
    (tmp_path / "junk.mcap").write_bytes(b"\x89MCAP0\r\n not really")
    with pytest.raises(InputError, match="cannot read the bag"):
        rosbag.read(BagSource(tmp_path / "junk.mcap"), ["hip"])
    with pytest.raises(InputError, match="carries transforms; name the camera's with pose_frames"):
        t_j, *_ = write_bag(tmp_path / "tf_like", StoragePlugin.SQLITE3)  # a PoseStamped bag read as TF below
        from rosbags.rosbag2 import Writer as W2

        with W2(tmp_path / "tf", version=9, storage_plugin=StoragePlugin.SQLITE3) as w:
            w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
            w.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=TS)
        rosbag.read(BagSource(tmp_path / "tf", pose_topic="/tf"), ["hip"])


def test_calibrate_from_a_bag_equals_calibrate_from_its_files(tmp_path):
    """A 60 s walk at 200 Hz with ROS-epoch stamps, written as CSV/TUM and as a bag: the two calibrations are the
    same model (held-out error equal to 2 %), and the summary names the topics and counts."""
    import json

    import pandas as pd
    from helpers import held_out_errors, run_cli

    from poecal import datasets
    from poecal.geometry.robot import Robot

    out = tmp_path / "sim"
    r = run_cli("simulate", "--robot", "dyros_jet", "--duration", "60", "--actual", "random", "--seed", "4",
                "--format", "bag", "--pose-type", "Odometry", "--stamp-start", "1.7e9", "--out", out)
    assert r.returncode == 0, r.stderr
    common = ["--urdf", out / "nominal.urdf", "--left-foot", "L_Sole", "--right-foot", "R_Sole", "--camera", "Camera",
              "--noise-std", "0.115mm,0.058mrad", "--no-report"]
    r1 = run_cli("calibrate", *common, "--joints", out / "joints.csv", "--poses", out / "camera.tum", "--out",
                 tmp_path / "files")
    r2 = run_cli("calibrate", *common, "--bag", out / "bag", "--pose-topic", "/vo/pose", "--out", tmp_path / "bag")
    assert r1.returncode == 0 and r2.returncode == 0, r1.stderr + r2.stderr
    robot = Robot.load(datasets.robot_spec("dyros_jet"))
    errs = [held_out_errors(robot, pd.read_parquet(tmp_path / k / "parameters.parquet").calibrated.to_numpy())
            .mean() for k in ("files", "bag")]
    assert abs(errs[1] - errs[0]) <= 0.02 * errs[0], errs
    src = json.loads((tmp_path / "bag" / "summary.json").read_text())["data"]["source"]
    assert src["joint_topic"]["messages"] == 12001 and src["pose_topic"]["type"] == "nav_msgs/msg/Odometry"
    r3 = run_cli("calibrate", *common, "--bag", out / "bag", "--pose-topic", "/odom", "--out", tmp_path / "x")
    assert r3.returncode == 2 and "no topic '/odom' for the poses; the bag has /joint_states (JointState), " \
        "/vo/pose (Odometry)" in r3.stderr and "Traceback" not in r3.stderr


def _joint_bag(path, stamps, names_of):
    """A bag of JointState messages at ``stamps`` (names per message from ``names_of(k)``) and three poses."""
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        cj = w.add_connection("/joint_states", "sensor_msgs/msg/JointState", typestore=TS)
        cp = w.add_connection("/vo/pose", "geometry_msgs/msg/PoseStamped", typestore=TS)
        for k, t in enumerate(stamps):
            names = names_of(k)
            msg = T["sensor_msgs/msg/JointState"](header=header(t), name=names, position=np.arange(len(names)) * 0.1,
                                                  velocity=np.array([], float), effort=np.array([], float))
            w.write(cj, int(100e9) + k * 1000, TS.serialize_cdr(msg, "sensor_msgs/msg/JointState"))
        for k in range(3):
            msg = T["geometry_msgs/msg/PoseStamped"](header=header(100.0 + k / 30), pose=pose_msg([0, 0, 0], [0, 0, 0, 1]))
            w.write(cp, int(100e9) + k, TS.serialize_cdr(msg, "geometry_msgs/msg/PoseStamped"))


def test_a_joint_named_twice_and_stamps_that_go_backwards_are_errors_as_in_a_csv(tmp_path):
    stamps = 100.0 + np.arange(20) * 0.01
    _joint_bag(tmp_path / "twice", stamps, lambda k: ["hip", "knee", "hip"] if k == 7 else ["hip", "knee"])
    with pytest.raises(InputError, match=r"message 8 on '/joint_states' names joint\(s\) \['hip'\] twice"):
        rosbag.read(BagSource(tmp_path / "twice"), ["hip", "knee"])
    back = stamps.copy()
    back[12] = back[10] - 0.001
    _joint_bag(tmp_path / "back", back, lambda k: ["hip", "knee"])
    with pytest.raises(InputError, match="the stamps on '/joint_states' go backwards at message 13"):
        rosbag.read(BagSource(tmp_path / "back"), ["hip", "knee"])
    _joint_bag(tmp_path / "fine", stamps, lambda k: ["hip", "knee"])  # the same bag in order reads
    walk = rosbag.read(BagSource(tmp_path / "fine"), ["hip", "knee"])
    np.testing.assert_allclose(walk.joints.time_s, stamps, atol=1e-9)


def test_wrong_pose_frames_name_the_transforms_the_bag_has(dyros, tmp_path):
    """A /tf bag read with frames it does not carry: the one-line error lists the frame pairs it does carry."""
    from poecal import simulate as S

    sim = S.simulate(dyros, S.Gait(duration_s=2.0), S.Noise.preset("paper"), seed=2)
    rosbag.write(tmp_path / "b", sim.joint_log(), sim.pose_log(), pose_type="TFMessage")
    with pytest.raises(InputError, match=r"no transform map -> camera .the bag has (--pose-frames|pose_frames) odom camera") as e:
        rosbag.read(BagSource(tmp_path / "b", pose_frames=("map", "camera")), dyros.joint_names)
    assert "\n" not in str(e.value)
