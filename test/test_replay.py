"""``regformer replay``: a tiny rosbag2 bag published through rclpy, received over real DDS."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from nav_msgs.msg import Odometry  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import PointCloud2  # noqa: E402

from regformer_ros.cli.main import main as cli_main  # noqa: E402
from regformer_ros.data.bag import ODOMETRY, POINTCLOUD2, cloud_to_cdr, jazzy_typestore  # noqa: E402
from regformer_ros.ros.msgconv import stamp_to_ns  # noqa: E402
from regformer_ros.ros.pointcloud2 import decode, field_names  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NS = 1_000_000_000
N = 5
T0 = 1_600_000_000 * NS
LOG_OFFSET = 7_000_000  # bag log times lag the header stamps, as a recorder's do


def _clouds():
    rng = np.random.default_rng(1)
    return [np.c_[rng.normal(0, 10, (300 + 7 * i, 3)), rng.uniform(0, 1, 300 + 7 * i)]
            .astype(np.float32) for i in range(N)]


def _odometry_cdr(ts, i, stamp_ns):
    ty = ts.types
    Time, Header = ty["builtin_interfaces/msg/Time"], ty["std_msgs/msg/Header"]
    geo = {k: ty[f"geometry_msgs/msg/{k}"] for k in
           ("Point", "Quaternion", "Pose", "Vector3", "Twist", "PoseWithCovariance",
            "TwistWithCovariance")}
    sec, nsec = divmod(stamp_ns, NS)
    msg = ty[ODOMETRY](
        header=Header(stamp=Time(sec=sec, nanosec=nsec), frame_id="odom"),
        child_frame_id="lidar_top",
        pose=geo["PoseWithCovariance"](
            pose=geo["Pose"](position=geo["Point"](x=1.5 * i, y=-0.25 * i, z=0.0),
                             orientation=geo["Quaternion"](x=0.0, y=0.0, z=0.0, w=1.0)),
            covariance=np.arange(36, dtype=np.float64)),
        twist=geo["TwistWithCovariance"](
            twist=geo["Twist"](linear=geo["Vector3"](x=15.0, y=0.0, z=0.0),
                               angular=geo["Vector3"](x=0.0, y=0.0, z=0.1)),
            covariance=np.zeros(36)))
    return bytes(ts.serialize_cdr(msg, ODOMETRY))


@pytest.fixture(scope="module")
def tiny_bag(tmp_path_factory):
    """5 clouds (x, y, z, intensity) at 20 Hz on /points plus ground truth on /gt."""
    from rosbags.rosbag2 import StoragePlugin, Writer

    ts = jazzy_typestore()
    path = tmp_path_factory.mktemp("bag") / "tiny"
    clouds = _clouds()
    stamps = [T0 + i * 50_000_000 for i in range(N)]
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c_pts = w.add_connection("/points", POINTCLOUD2, typestore=ts)
        c_gt = w.add_connection("/gt", ODOMETRY, typestore=ts)
        for i, (pts, s) in enumerate(zip(clouds, stamps)):
            w.write(c_pts, s + LOG_OFFSET, cloud_to_cdr(pts, s, "lidar_top"))
            w.write(c_gt, s + LOG_OFFSET + 1000, _odometry_cdr(ts, i, s))
    return path, clouds, stamps


def test_replay_publishes_the_recorded_messages(tiny_bag, ros_test_node):
    path, clouds, stamps = tiny_bag
    ros = ros_test_node("replay_test")
    node = ros.node
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    got_pts, got_gt, got_clock = [], [], []
    node.create_subscription(PointCloud2, "/replay_t/points", got_pts.append, qos)
    node.create_subscription(Odometry, "/gt", got_gt.append, qos)
    node.create_subscription(Clock, "/clock", got_clock.append, QoSProfile(depth=100))
    cmd = [sys.executable, "-m", "regformer_ros.cli.main", "replay", str(path), "--reliable",
           "--rate", "2.0", "--clock", "200", "--remap", "/points:=/replay_t/points",
           "--wait-for-subscribers", "30", "--start-delay", "0.3", "--quiet"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=dict(os.environ), cwd=REPO)
    try:
        ros.spin_until(lambda: len(got_pts) == N and len(got_gt) == N, 60,
                       stop=lambda: proc.poll() is not None and proc.returncode != 0)
        out, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, err
    assert f"published {2 * N} messages" in err
    assert len(got_pts) == N and len(got_gt) == N

    # Same stamps (header, not log time), frame ids, fields and points as recorded.
    assert [stamp_to_ns(m.header.stamp) for m in got_pts] == stamps
    assert all(m.header.frame_id == "lidar_top" for m in got_pts)
    for m, pts in zip(got_pts, clouds):
        assert field_names(m) == ("x", "y", "z", "intensity")
        np.testing.assert_array_equal(decode(m, ("x", "y", "z", "intensity")), pts)
    for i, m in enumerate(got_gt):
        assert stamp_to_ns(m.header.stamp) == stamps[i]
        assert (m.header.frame_id, m.child_frame_id) == ("odom", "lidar_top")
        assert (m.pose.pose.position.x, m.pose.pose.position.y) == (1.5 * i, -0.25 * i)
        assert list(m.pose.covariance) == list(range(36))
        assert m.twist.twist.angular.z == 0.1
    # /clock follows the bag's log time: never backwards, within the bag's time span.
    clock = [stamp_to_ns(c.clock) for c in got_clock]
    assert clock and clock == sorted(clock)
    assert T0 + LOG_OFFSET <= clock[0] and clock[-1] <= stamps[-1] + LOG_OFFSET + 1000


@pytest.mark.parametrize("argv, words", [
    (["--topics", "/nope"], "topic '/nope' is not in"),
    (["--rate", "0"], "--rate must be a positive number"),
    (["--clock", "-5"], "--clock HZ must be positive"),
    (["--remap", "points:=x"], "expected /FROM:=/TO"),
    (["--remap", "/other:=/x"], "not a replayed topic"),
])
def test_replay_bad_input_is_one_line_and_exit_2(tiny_bag, capsys, argv, words):
    path, _, _ = tiny_bag
    assert cli_main(["replay", str(path)] + argv) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1 and err.startswith("regformer: error:")


def test_replay_missing_or_broken_bag(tmp_path, capsys):
    assert cli_main(["replay", str(tmp_path / "none")]) == 2
    assert "bag not found" in capsys.readouterr().err
    (tmp_path / "broken").mkdir()
    assert cli_main(["replay", str(tmp_path / "broken")]) == 2
    err = capsys.readouterr().err.strip()
    assert "not a rosbag2 bag" in err and len(err.splitlines()) == 1


def test_replay_help():
    out = subprocess.run([sys.executable, "-m", "regformer_ros.cli.main", "replay", "--help"],
                         capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0
    for flag in ("--topics", "--rate", "--loop", "--clock", "--reliable", "--start-delay"):
        assert flag in out.stdout


def test_replay_a_bag_into_the_node(tiny_bag, ros_test_node, tmp_path):
    """End to end: bag -> regformer replay (--clock) -> registration_node (use_sim_time)."""
    import signal

    import torch
    from geometry_msgs.msg import PoseWithCovarianceStamped
    from regformer_ros.model.regformer import RegFormer, RegFormerConfig
    from regformer_ros.protocol import sensor_preset
    from regformer_ros.registration.registrar import save_weights

    path, clouds, stamps = tiny_bag
    torch.manual_seed(0)
    weights = tmp_path / "untrained_16x256.pt"
    save_weights(weights, RegFormer(RegFormerConfig(sensor=sensor_preset("vlp16", width=256))))
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log = tmp_path / "node.log"
    node_proc = subprocess.Popen(
        [sys.executable, "-m", "regformer_ros.ros.node", "--ros-args", "-r", "__ns:=/t_rep",
         "-p", f"weights:={weights}", "-p", "use_sim_time:=true", "-p", "torch_threads:=1",
         "-p", "refine:=none",  # random clouds: this test is about the replay plumbing
         "-p", "qos_reliability:=reliable", "-p", "qos_depth:=20", "-p", "queue_size:=10"],
        stdout=open(log, "w"), stderr=subprocess.STDOUT, env=env, cwd=REPO)
    ros = ros_test_node("replay_e2e")
    node = ros.node
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    odom, rel = [], []
    node.create_subscription(Odometry, "/t_rep/regformer/odometry", odom.append, qos)
    node.create_subscription(PoseWithCovarianceStamped, "/t_rep/regformer/relative_pose",
                             rel.append, qos)
    replay = None
    try:
        # Our subscriptions must be matched with the node's publishers before any scan goes
        # out (volatile durability: what is published before matching is never delivered).
        died = lambda: node_proc.poll() is not None  # noqa: E731
        ros.spin_until(lambda: node.count_publishers("/t_rep/regformer/odometry")
                       and node.count_publishers("/t_rep/regformer/relative_pose"), 60, stop=died)
        assert not died(), log.read_text()
        # This side sees the node's publishers before their side has matched our readers, and
        # rclpy shows no publisher's matched count from here: one second for the other side.
        ros.spin_until(lambda: False, 1.0)
        # The replay waits for the node's subscription (the node needs a few s to start).
        replay = subprocess.Popen(
            [sys.executable, "-m", "regformer_ros.cli.main", "replay", str(path), "--topics",
             "/points", "--remap", "/points:=/t_rep/points", "--reliable", "--clock",
             "--wait-for-subscribers", "60", "--start-delay", "0.5", "--quiet"],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env, cwd=REPO)
        ros.spin_until(lambda: len(odom) >= N and len(rel) >= N - 1, 90, stop=died)
        assert not died(), log.read_text()
        _out, err = replay.communicate(timeout=30)
        assert replay.returncode == 0, err
    finally:
        if replay is not None and replay.poll() is None:
            replay.kill()
        if node_proc.poll() is None:
            node_proc.send_signal(signal.SIGINT)
            node_proc.wait(10)
    assert [stamp_to_ns(m.header.stamp) for m in odom] == stamps, log.read_text()
    assert [stamp_to_ns(m.header.stamp) for m in rel] == stamps[:-1]   # the older scans
    assert all(m.header.frame_id == "odom" and m.child_frame_id == "base_link" for m in odom)
    assert node_proc.returncode == 0 and "Traceback" not in log.read_text()
