"""ROS 2 bags (sqlite3 and MCAP) written with rosbags' own writer, read back through poecal.rosbag."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from poecal import rosbag
from poecal.rosbag import BagSource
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
