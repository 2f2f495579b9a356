"""Pose and stamp conversions between ROS messages (rclpy and rosbags) and numpy."""
from __future__ import annotations

import numpy as np
import pytest
from geometry_msgs.msg import Pose, PoseStamped, TransformStamped
from nav_msgs.msg import Odometry
from rosbags.typesys import Stores, get_typestore

from regformer_ros.geometry import euler_to_matrix, make_transform
from regformer_ros.ros.msgconv import (pose_fields, pose_msg_to_matrix, pose_of, set_pose,
                                       tf_of_odometry, transform_msg_to_matrix)

TS = get_typestore(Stores.ROS2_JAZZY)


def test_pose_round_trip_on_rclpy_and_rosbags_messages():
    T = make_transform(euler_to_matrix(0.3, -0.2, 2.9), [1.5, -2.0, 0.25])
    msg = Pose()
    set_pose(msg, T)
    np.testing.assert_allclose(pose_msg_to_matrix(msg), T, atol=1e-12)
    (px, py, pz), (x, y, z, w) = pose_fields(T)
    assert (msg.orientation.x, msg.orientation.w) == (x, w) and w >= 0 and msg.position.z == pz
    rb = TS.types["geometry_msgs/msg/Pose"](
        position=TS.types["geometry_msgs/msg/Point"](x=px, y=py, z=pz),
        orientation=TS.types["geometry_msgs/msg/Quaternion"](x=x, y=y, z=z, w=w))
    np.testing.assert_array_equal(pose_msg_to_matrix(rb), pose_msg_to_matrix(msg))
    odo, ps = Odometry(), PoseStamped()
    odo.pose.pose, ps.pose = msg, msg
    assert pose_of(odo) is odo.pose.pose and pose_of(ps) is ps.pose


def test_bad_orientation_is_an_error():
    msg = Pose()
    msg.orientation.w = 0.0
    with pytest.raises(ValueError, match="quaternion"):
        pose_msg_to_matrix(msg)
    msg.orientation.w, msg.position.x = 1.0, float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        pose_msg_to_matrix(msg)


def test_tf_of_odometry_is_the_odometry_pose_in_its_frames():
    """What the node broadcasts on /tf (where tf2_ros exists) is the odometry message's pose:
    same stamp, parent and child frames, the same floats."""
    T = make_transform(euler_to_matrix(-0.1, 0.05, 1.2), [10.0, -3.5, 0.4])
    odo = Odometry()
    odo.header.frame_id, odo.child_frame_id = "odom", "base_link"
    odo.header.stamp.sec, odo.header.stamp.nanosec = 1700000000, 123456789
    set_pose(odo.pose.pose, T)
    tf = tf_of_odometry(odo, TransformStamped())
    assert isinstance(tf, TransformStamped)
    assert (tf.header.frame_id, tf.child_frame_id) == ("odom", "base_link")
    assert (tf.header.stamp.sec, tf.header.stamp.nanosec) == (1700000000, 123456789)
    np.testing.assert_array_equal(transform_msg_to_matrix(tf.transform),
                                  pose_msg_to_matrix(odo.pose.pose))
    np.testing.assert_allclose(transform_msg_to_matrix(tf.transform), T, atol=1e-12)
    bad = TransformStamped()
    bad.transform.rotation.w = 0.0
    with pytest.raises(ValueError, match="quaternion"):
        transform_msg_to_matrix(bad.transform)
