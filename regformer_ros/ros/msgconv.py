"""One home for ROS message <-> numpy conversions of poses and time stamps.

Works on rclpy messages and on rosbags' deserialised ones alike (both have the same field
names). Quaternions: ROS messages order them x, y, z, w; ``geometry`` uses (w, x, y, z).
"""
from __future__ import annotations

import math
from typing import Any, Tuple

import numpy as np

from ..geometry import matrix_to_quat_np, quat_to_matrix_np


def stamp_to_ns(stamp: Any) -> int:
    """Integer nanoseconds of a ROS time stamp.

    Accepts a ``builtin_interfaces/Time`` of rclpy or rosbags (``sec``, ``nanosec``), a ROS 1
    style stamp (``secs``, ``nsecs``), an ``rclpy.time.Time`` (``nanoseconds``), a header or
    message with a ``stamp`` / ``header.stamp``, or an int (returned as is).
    """
    if isinstance(stamp, (int, np.integer)) and not isinstance(stamp, (bool, np.bool_)):
        return int(stamp)
    if hasattr(stamp, "sec") and hasattr(stamp, "nanosec"):
        return int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    if hasattr(stamp, "secs") and hasattr(stamp, "nsecs"):
        return int(stamp.secs) * 1_000_000_000 + int(stamp.nsecs)
    if hasattr(stamp, "nanoseconds"):
        return int(stamp.nanoseconds)
    if hasattr(stamp, "header"):
        return stamp_to_ns(stamp.header)
    if hasattr(stamp, "stamp"):
        return stamp_to_ns(stamp.stamp)
    raise TypeError(f"stamp_to_ns: not a time stamp: {type(stamp).__name__}")


def ns_to_sec_nanosec(ns: int) -> Tuple[int, int]:
    """Split integer nanoseconds into ``(sec, nanosec)`` with ``0 <= nanosec < 1e9``."""
    sec, nanosec = divmod(int(ns), 1_000_000_000)
    return int(sec), int(nanosec)


def covariance_field(cov: np.ndarray) -> list:
    """(6, 6) -> the 36 row-major floats of a ROS covariance field (symmetrised)."""
    cov = 0.5 * (np.asarray(cov, dtype=np.float64) + np.asarray(cov, dtype=np.float64).T)
    return [float(v) for v in cov.reshape(-1)]


def pose_fields(T: np.ndarray) -> Tuple[Tuple[float, float, float],
                                        Tuple[float, float, float, float]]:
    """(4, 4) -> position (x, y, z) and orientation (x, y, z, w) as ROS messages order them."""
    w, x, y, z = matrix_to_quat_np(np.asarray(T, dtype=np.float64)[:3, :3])
    px, py, pz = (float(v) for v in np.asarray(T, dtype=np.float64)[:3, 3])
    return (px, py, pz), (float(x), float(y), float(z), float(w))


def set_pose(pose: Any, T: np.ndarray) -> None:
    """geometry_msgs/Pose (a mutable rclpy message) <- (4, 4)."""
    (px, py, pz), (x, y, z, w) = pose_fields(T)
    pose.position.x, pose.position.y, pose.position.z = px, py, pz
    pose.orientation.x, pose.orientation.y = x, y
    pose.orientation.z, pose.orientation.w = z, w


def pose_of(msg: Any) -> Any:
    """geometry_msgs/Pose of an Odometry, PoseStamped or PoseWithCovarianceStamped."""
    p = msg.pose
    return p.pose if hasattr(p, "pose") else p


def pose_msg_to_matrix(pose: Any) -> np.ndarray:
    """geometry_msgs/Pose (rosbags or rclpy) -> (4, 4) float64 (quaternion normalised)."""
    return _matrix(pose.position, pose.orientation)


def _matrix(position: Any, orientation: Any) -> np.ndarray:
    """A Point / Vector3 and a Quaternion message -> (4, 4) float64 (quaternion normalised)."""
    q = np.array([orientation.w, orientation.x, orientation.y, orientation.z],
                 dtype=np.float64)
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 1e-9:
        raise ValueError(f"invalid orientation quaternion {q.tolist()}")
    T = np.eye(4)
    T[:3, :3] = quat_to_matrix_np(q / n)
    T[:3, 3] = (position.x, position.y, position.z)
    if not np.all(np.isfinite(T)):
        raise ValueError("non-finite position")
    return T


def tf_of_odometry(odom: Any, tf: Any) -> Any:
    """The odom -> base transform of a nav_msgs/Odometry, written into ``tf`` (a fresh
    geometry_msgs/TransformStamped) and returned: the same header (stamp, parent frame), child
    frame id, and the pose's position and orientation as translation and rotation, the very
    floats the Odometry carries (what the node broadcasts on /tf)."""
    tf.header = odom.header
    tf.child_frame_id = odom.child_frame_id
    p, q = odom.pose.pose.position, odom.pose.pose.orientation
    tf.transform.translation.x, tf.transform.translation.y = p.x, p.y
    tf.transform.translation.z = p.z
    tf.transform.rotation = q
    return tf


def transform_msg_to_matrix(transform: Any) -> np.ndarray:
    """geometry_msgs/Transform (rosbags or rclpy) -> (4, 4) float64 (quaternion normalised)."""
    return _matrix(transform.translation, transform.rotation)
