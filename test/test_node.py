"""registration_node end to end: real rclpy, real DDS (Fast DDS), the node in its own process.

The node runs an untrained network on a small projection (16 x 256, a weight file written
here with ``save_weights``) so that a pair takes milliseconds; what is checked is behaviour:
pairing, composition, frames, stamps, conjugation, reset, bad input, drops, statistics. The
test process feeds synthetic clouds and records every output; it also runs the same network
on the same clouds to check the node registered the right scans in the right order.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

rclpy = pytest.importorskip("rclpy")
from rclpy.context import Context  # noqa: E402
from rclpy.qos import QoSProfile, ReliabilityPolicy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from geometry_msgs.msg import PoseWithCovarianceStamped  # noqa: E402
from nav_msgs.msg import Odometry, Path as PathMsg  # noqa: E402
from sensor_msgs.msg import PointCloud2, PointField  # noqa: E402
from std_srvs.srv import Trigger  # noqa: E402

from regformer_ros.geometry import euler_to_matrix, invert_transform, make_transform  # noqa: E402
from regformer_ros.geometry import (conjugate_covariance, extrinsic_matrix,  # noqa: E402
                                    twist_from_relative)
from regformer_ros.odometry.odometry import DEFAULT_RELATIVE_FALLBACK  # noqa: E402
from regformer_ros.ros.msgconv import pose_msg_to_matrix, set_pose, stamp_to_ns  # noqa: E402
from regformer_ros.ros.pointcloud2 import encode  # noqa: E402
from conftest import RosTestNode  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
NS = 1_000_000_000
DT = 100_000_000            # 10 Hz stamps
T0 = 1_700_000_000 * NS     # a realistic epoch stamp
EXT_T = [1.2, -0.3, 1.8]
EXT_R = [0.0, 0.05, math.pi / 2]
FRAME = "velodyne"


# ------------------------------------------------------------------------------------ helpers

def _world(seed=0, n=3000):
    rng = np.random.default_rng(seed)
    ground = np.c_[rng.uniform(-40, 40, (n // 2, 2)), np.full(n // 2, -1.7)]
    walls = np.c_[rng.uniform(-40, 40, n - n // 2), rng.choice([-8.0, 9.0], n - n // 2),
                  rng.uniform(-1.7, 4.0, n - n // 2)]
    return np.concatenate([ground, walls]) + rng.normal(0, 0.02, (n, 3))


WORLD = _world()


def scan(i):
    """(3000, 3) float32: the world seen from pose i (x 0.8 m per scan, yawing 1 deg)."""
    P = make_transform(euler_to_matrix(0.0, 0.0, math.radians(i)), [0.8 * i, 0.05 * i, 0.0])
    return ((WORLD - P[:3, 3]) @ P[:3, :3]).astype(np.float32)


def fmt(v):
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(repr(float(x)) for x in v) + "]"
    return str(v) if v != "" else '""'


def start_node(log_path, ns, **params):
    cmd = [sys.executable, "-m", "regformer_ros.ros.node", "--ros-args", "-r", f"__ns:={ns}"]
    for k, v in params.items():
        cmd += ["-p", f"{k}:={fmt(v)}"]
    log = open(log_path, "w")
    env = dict(os.environ, PYTHONUNBUFFERED="1", RCUTILS_LOGGING_BUFFERED_STREAM="0")
    return subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env, cwd=REPO)


def stop_node(proc, log_path):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    text = Path(log_path).read_text()
    assert "Traceback" not in text, text
    return proc.returncode, text


def diag_values(msg):
    return {kv.key: kv.value for kv in msg.status[0].values}


class Peer:
    """The test side of the graph: publishes clouds, records the node's outputs."""

    def __init__(self, domain, ns):
        self.ros = RosTestNode(domain, f"test_peer_{ns.strip('/')}")
        self.ctx, self.node, self.executor = self.ros.ctx, self.ros.node, self.ros.executor
        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        self.ns = ns
        self.pub = self.node.create_publisher(PointCloud2, f"{ns}/points", qos)
        self.odom, self.rel, self.paths, self.diags, self.pairs = [], [], [], [], []
        self.predicted = []
        n = self.node
        n.create_subscription(Odometry, f"{ns}/regformer/odometry", self.odom.append, qos)
        n.create_subscription(Odometry, f"{ns}/regformer/odometry_predicted",
                              self.predicted.append, qos)
        n.create_subscription(PoseWithCovarianceStamped, f"{ns}/regformer/relative_pose",
                              self.rel.append, qos)
        n.create_subscription(PathMsg, f"{ns}/regformer/relative_pose_scans", self.pairs.append,
                              qos)
        n.create_subscription(PathMsg, f"{ns}/regformer/path", self.paths.append, qos)
        n.create_subscription(DiagnosticArray, f"{ns}/regformer/diagnostics", self.diags.append,
                              qos)
        self.reset_client = n.create_client(Trigger, f"{ns}/regformer/reset")

    def close(self):
        self.ros.close()

    def spin_until(self, pred, timeout, proc=None, what="condition"):
        died = (lambda: proc.poll() is not None) if proc is not None else None
        if self.ros.spin_until(pred, timeout, step=0.02, stop=died):
            return
        if died is not None and died():
            pytest.fail(f"node exited (rc {proc.returncode}) while waiting for {what}")
        pytest.fail(f"timed out after {timeout} s waiting for {what}")

    def wait_ready(self, proc, timeout=60):
        odom_topic = f"{self.ns}/regformer/odometry"
        self.spin_until(lambda: self.pub.get_subscription_count() > 0
                        and self.node.count_publishers(odom_topic) > 0
                        and self.node.count_publishers(f"{self.ns}/regformer/diagnostics") > 0
                        and self.node.count_publishers(f"{self.ns}/regformer/relative_pose") > 0
                        and self.reset_client.service_is_ready(),
                        timeout, proc, "the node to appear on the graph")
        # This side sees the node's endpoints before the node's side has matched ours, and
        # rclpy shows no remote reader's / writer's match state: one second for it.
        self.ros.spin_until(lambda: False, 1.0, step=0.02)

    def send(self, points, stamp_ns, frame=FRAME):
        self.pub.publish(encode(points, frame, stamp_ns))

    def send_msg(self, msg):
        self.pub.publish(msg)

    def reset(self, proc):
        fut = self.reset_client.call_async(Trigger.Request())
        self.spin_until(fut.done, 10, proc, "the reset service")
        return fut.result()

    def clear(self):
        for lst in (self.odom, self.rel, self.paths, self.diags, self.pairs, self.predicted):
            lst.clear()

    def rel_by_newer(self):
        """{newer scan's stamp: relative pose message}. A relative pose is stamped with its
        OLDER scan; the relative_pose_scans message with the same header and pose names the
        newer one ([1])."""
        out = {}
        for m in self.rel:
            old = stamp_to_ns(m.header.stamp)
            T = pose_msg_to_matrix(m.pose.pose)
            match = [stamp_to_ns(p.poses[1].header.stamp) for p in self.pairs
                     if stamp_to_ns(p.header.stamp) == old
                     and np.allclose(pose_msg_to_matrix(p.poses[1].pose), T, atol=1e-12)]
            assert match, f"no relative_pose_scans message for the relative pose at {old}"
            out[match[0]] = m
        return out

    def newer_stamps(self):
        """The newer scans' stamps of the pairs published so far (relative_pose_scans)."""
        return {stamp_to_ns(p.poses[1].header.stamp) for p in self.pairs}

    def odom_stamps(self):
        return [stamp_to_ns(m.header.stamp) for m in self.odom]

    def wait_odom(self, stamp_ns, proc, timeout=30):
        self.spin_until(lambda: stamp_ns in self.odom_stamps(), timeout, proc,
                        f"odometry stamped {stamp_ns}")

    def wait_odom_or_prediction(self, stamp_ns, proc, timeout=30):
        """Odometry (verified) or a prediction (regformer/odometry_predicted) for a scan."""
        self.spin_until(lambda: stamp_ns in self.odom_stamps() or stamp_ns in {
            stamp_to_ns(m.header.stamp) for m in self.predicted}, timeout, proc,
            f"odometry or a prediction stamped {stamp_ns}")

    def fresh_diag(self, proc):
        """Values of a diagnostics message published after this call (not one in flight)."""
        self.diags.clear()
        self.spin_until(lambda: len(self.diags) >= 2, 10, proc, "fresh diagnostics")
        return diag_values(self.diags[-1])

    def wait_diag(self, pred, proc, timeout=20):
        def ok():
            return bool(self.diags) and pred(diag_values(self.diags[-1]))
        self.spin_until(ok, timeout, proc, "diagnostics")
        return diag_values(self.diags[-1])


def lockstep(peer, proc, indices, stamps, frame=FRAME):
    """Send scans one at a time, each after the previous one's odometry arrived."""
    for i, s in zip(indices, stamps):
        peer.send(scan(i), s, frame)
        peer.wait_odom(s, proc)


def assert_composes(odom_msgs, rel_msgs, targets):
    """odometry[k] == odometry[targets[k]] @ relative(for k); ``rel_msgs``: {newer scan's
    stamp: relative pose message}."""
    poses = [pose_msg_to_matrix(m.pose.pose) for m in odom_msgs]
    rel_by_stamp = {s: pose_msg_to_matrix(m.pose.pose) for s, m in rel_msgs.items()}
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-12)
    for k in range(1, len(poses)):
        s = stamp_to_ns(odom_msgs[k].header.stamp)
        assert s in rel_by_stamp, f"no relative pose for scan {k}"
        np.testing.assert_allclose(poses[k], poses[targets[k]] @ rel_by_stamp[s], atol=1e-6)
    return poses, rel_by_stamp


def levelled_network(registrar, source, target):
    """What the main node publishes with refine none for (source, target): the network's T on
    both scans levelled by the mount rotation M, in base_link: E_t T E_t^-1 (E = E_t M; the
    same motion as E T_lidar E^-1 with T_lidar = M^-1 T M) -> (that, (T, E_t))."""
    E = extrinsic_matrix(EXT_T, EXT_R)
    M = E[:3, :3].astype(np.float32)
    T = registrar.register(source @ M.T, target @ M.T).transform
    E_t = make_transform(np.eye(3), E[:3, 3])
    return E_t @ T @ invert_transform(E_t), (T, E_t)


def assert_pairs_name_their_scans(peer, composes=True):
    """Every relative pose has a relative_pose_scans message that names both of its scans:
    same header (stamped with the older scan), [0] the older scan (identity), [1] the newer
    one (the relative pose), and (``composes``: where tracking and the network lane register
    the same pairs, gap 1 with refine none) the odometry at those two stamps composes with it
    -> {newer stamp: older stamp}."""
    rel = peer.rel_by_newer()
    odom = {stamp_to_ns(m.header.stamp): pose_msg_to_matrix(m.pose.pose) for m in peer.odom}
    assert len(peer.pairs) == len(peer.rel)
    older_of = {}
    for m in peer.pairs:
        assert len(m.poses) == 2
        old_s, newer = (stamp_to_ns(p.header.stamp) for p in m.poses)
        assert newer in rel and m.header.frame_id == rel[newer].header.frame_id
        assert stamp_to_ns(m.header.stamp) == old_s == stamp_to_ns(rel[newer].header.stamp)
        assert old_s < newer
        np.testing.assert_allclose(pose_msg_to_matrix(m.poses[0].pose), np.eye(4), atol=1e-12)
        T = pose_msg_to_matrix(m.poses[1].pose)
        np.testing.assert_allclose(T, pose_msg_to_matrix(rel[newer].pose.pose), atol=1e-12)
        if composes:
            np.testing.assert_allclose(odom[newer], odom[old_s] @ T, atol=1e-6)
        older_of[newer] = old_s
    return older_of


# ----------------------------------------------------------------------------------- fixtures

@pytest.fixture(scope="module")
def weights(tmp_path_factory):
    """An untrained network on a small 16 x 256 image, saved as a weight file."""
    import torch
    from regformer_ros.model.regformer import RegFormer, RegFormerConfig
    from regformer_ros.protocol import sensor_preset
    from regformer_ros.registration.registrar import save_weights

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("weights") / "untrained_16x256.pt"
    save_weights(path, RegFormer(RegFormerConfig(sensor=sensor_preset("vlp16", width=256))),
                 meta={"trained": False, "note": "test weights"})
    return path


@pytest.fixture(scope="module")
def registrar(weights):
    import torch
    from regformer_ros.registration.registrar import Registrar
    torch.set_num_threads(1)  # 2 shared cores: more threads only make it slower and erratic
    return Registrar.load(weights)


@pytest.fixture(scope="module")
def main_node(ros_domain_id, weights, tmp_path_factory):
    """gap 1, a rotated + offset LiDAR, reliable input, fast stats, in namespace /t_main."""
    log = tmp_path_factory.mktemp("node") / "main_node.log"
    ns = "/t_main"
    proc = start_node(log, ns, weights=str(weights), gap=1, refine="none", sensor="weights",
                      qos_reliability="reliable",
                      qos_depth=100, extrinsic_translation=EXT_T, extrinsic_rotation=EXT_R,
                      stats_interval=0.3, path_interval=0.0, torch_threads=1,
                      odom_frame="odom_t", base_frame="base_t", warn_throttle=0.0)
    peer = Peer(ros_domain_id, ns)
    try:
        peer.wait_ready(proc)
        yield proc, peer, log
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
        assert rc == 0, text


# --------------------------------------------------------------------------------------- tests

def test_every_pair_composes_with_frames_stamps_twist_and_network(main_node, registrar):
    proc, peer, log = main_node
    assert peer.reset(proc).success
    peer.clear()
    n = 6
    stamps = [T0 + k * DT for k in range(n)]
    lockstep(peer, proc, range(n), stamps)
    peer.spin_until(lambda: len(peer.rel) == n - 1, 5, proc, "relative poses")
    assert peer.odom_stamps() == stamps
    # stamped with the older scan: tf2 transforming a relative pose into odom at its stamp
    # gives the newer scan's pose
    assert [stamp_to_ns(m.header.stamp) for m in peer.rel] == stamps[:-1]
    peer.spin_until(lambda: len(peer.pairs) == n - 1, 5, proc, "relative pose scans")
    poses, rel = assert_composes(peer.odom, peer.rel_by_newer(), [None] + list(range(n - 1)))
    assert assert_pairs_name_their_scans(peer) == dict(zip(stamps[1:], stamps[:-1]))

    E = extrinsic_matrix(EXT_T, EXT_R)
    rel_cov_by_stamp = {s: np.array(m.pose.covariance).reshape(6, 6)
                        for s, m in peer.rel_by_newer().items()}
    pose_var = []
    for k, m in enumerate(peer.odom):
        assert m.header.frame_id == "odom_t" and m.child_frame_id == "base_t"
        cov = np.array(m.pose.covariance).reshape(6, 6)
        np.testing.assert_allclose(cov, cov.T, atol=1e-12)
        assert np.linalg.eigvalsh(cov).min() > 0
        pose_var.append(np.diag(cov))
        if k:
            # refine none: each pair carries the fallback covariance, accumulated along the
            # trajectory (in the odom frame); the twist's is the pair's / dt^2
            assert (pose_var[k] >= pose_var[k - 1] - 1e-12).all()
            assert pose_var[k][:3].sum() >= 3 * 0.0025 * 0.99
            # The node ran the network on (source = newer scan, target = older scan), both
            # levelled by the mount rotation first, and reported the motion in base_link
            expect, (T, E_t) = levelled_network(registrar, scan(k), scan(k - 1))
            R = rel[stamps[k]]
            np.testing.assert_allclose(R, expect, atol=2e-5)
            rel_cov = conjugate_covariance(T, np.diag(DEFAULT_RELATIVE_FALLBACK), E_t)
            np.testing.assert_allclose(rel_cov_by_stamp[stamps[k]], rel_cov, rtol=1e-3,
                                       atol=1e-9)
            np.testing.assert_allclose(np.array(m.twist.covariance).reshape(6, 6),
                                       rel_cov / 0.01, rtol=1e-3, atol=1e-7)
            assert np.abs(R - T).max() > 1e-4  # the conjugation is visible
            tw = m.twist.twist
            got = [tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y,
                   tw.angular.z]
            np.testing.assert_allclose(got, twist_from_relative(R, 0.1), atol=1e-6)
    for m in peer.rel:
        assert m.header.frame_id == "base_t"
    # Path: every pose, in the odom frame, stamped like the scans.
    peer.spin_until(lambda: peer.paths and len(peer.paths[-1].poses) == n, 5, proc, "path")
    path = peer.paths[-1]
    assert path.header.frame_id == "odom_t" and stamp_to_ns(path.header.stamp) == stamps[-1]
    assert [stamp_to_ns(p.header.stamp) for p in path.poses] == stamps
    for p, P in zip(path.poses, poses):
        np.testing.assert_allclose(pose_msg_to_matrix(p.pose), P, atol=1e-12)
    text = log.read_text()
    assert "TF broadcast is off" in text and "ready:" in text
    assert "is the identity" not in text          # a mount is set


def _bad_clouds(stamp_ns):
    """(name, message) pairs of clouds the node must skip."""
    out = []
    m = encode(scan(0), FRAME, stamp_ns)
    m.fields = [PointField(name=c, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                for i, c in enumerate("abc")]
    out.append(("no xyz fields", m))
    m = encode(scan(0), FRAME, stamp_ns)
    m.point_step = 8  # z at offset 8 no longer fits in a point
    m.row_step = 8 * m.width
    out.append(("wrong point_step", m))
    m = encode(scan(0), FRAME, stamp_ns)
    m.row_step += 4  # data no longer matches row_step * height
    out.append(("wrong row_step", m))
    out.append(("all NaN", encode(np.full((500, 3), np.nan, np.float32), FRAME, stamp_ns)))
    out.append(("empty", encode(np.zeros((0, 3), np.float32), FRAME, stamp_ns)))
    out.append(("tiny", encode(scan(0)[:10], FRAME, stamp_ns)))
    return out


def test_bad_clouds_are_skipped_and_good_ones_after_them_processed(main_node, registrar):
    proc, peer, log = main_node
    assert peer.reset(proc).success
    before = peer.fresh_diag(proc)
    peer.clear()
    s0, s1 = T0 + 50 * DT, T0 + 51 * DT
    lockstep(peer, proc, [0], [s0])
    bad = _bad_clouds(s1)
    for _name, msg in bad:
        peer.send_msg(msg)
    peer.send(scan(1), s0)                      # duplicate stamp
    peer.send(scan(1), s0 - DT)                 # backwards stamp
    peer.send(scan(1), s1, frame="other_lidar")  # frame id change
    good = scan(1)
    good[::3] = np.nan                          # a good cloud with NaN rows: NaNs dropped
    peer.send(good, s1)
    peer.wait_odom(s1, proc)
    v = peer.wait_diag(lambda v: int(v["processed"]) >= int(before["processed"]) + 2, proc)
    assert v["mount"] == "parameters"           # extrinsic_* given: no mount warning
    assert "LiDAR mount unknown" not in peer.diags[-1].status[0].message

    assert peer.odom_stamps() == [s0, s1]       # nothing published for the bad ones
    assert [stamp_to_ns(m.header.stamp) for m in peer.rel] == [s0]    # the older scan
    d = {k: int(v[k]) - int(before[k]) for k in
         ("received", "processed", "rejected_points", "rejected_stamp", "rejected_frame",
          "dropped")}
    assert d == {"received": 2 + len(bad) + 3, "processed": 2, "rejected_points": len(bad),
                 "rejected_stamp": 2, "rejected_frame": 1, "dropped": 0}
    R, _ = levelled_network(registrar, good[np.isfinite(good).all(1)], scan(0))
    np.testing.assert_allclose(pose_msg_to_matrix(peer.rel[0].pose.pose), R, atol=2e-5)
    assert proc.poll() is None
    text = log.read_text()
    for words in ("cannot be decoded", "fewer than min_points", "duplicate stamp",
                  "goes backwards", "frame id changed"):
        assert words in text, words


def test_reset_restarts_at_identity(main_node, registrar):
    proc, peer, _log = main_node
    assert peer.reset(proc).success
    peer.clear()
    lockstep(peer, proc, [0, 1, 2], [T0 + 100 * DT, T0 + 101 * DT, T0 + 102 * DT])
    assert not np.allclose(pose_msg_to_matrix(peer.odom[-1].pose.pose), np.eye(4), atol=1e-9)
    res = peer.reset(proc)
    assert res.success and "3 scans" in res.message
    peer.clear()
    # After a reset an earlier stamp and another frame id are fine: a fresh start.
    lockstep(peer, proc, [5, 6], [T0 + 10 * DT, T0 + 11 * DT], frame="lidar_b")
    assert peer.odom_stamps() == [T0 + 10 * DT, T0 + 11 * DT]
    np.testing.assert_allclose(pose_msg_to_matrix(peer.odom[0].pose.pose), np.eye(4),
                               atol=1e-12)
    np.testing.assert_allclose(pose_msg_to_matrix(peer.odom[1].pose.pose),
                               levelled_network(registrar, scan(6), scan(5))[0], atol=2e-5)
    peer.spin_until(lambda: peer.paths and len(peer.paths[-1].poses) == 2, 5, proc, "path")


def test_latest_wins_drops_are_counted_and_reported(main_node):
    proc, peer, _log = main_node
    assert peer.reset(proc).success
    before = peer.fresh_diag(proc)
    peer.clear()
    n = 40
    stamps = [T0 + (200 + k) * DT for k in range(n)]
    for k, s in enumerate(stamps):  # a burst: far faster than the network
        peer.send(scan(k % 10), s)
    peer.wait_odom(stamps[-1], proc)  # the newest scan is never dropped
    v = peer.wait_diag(lambda v: int(v["received"]) - int(before["received"]) == n
                       and int(v["processed"]) - int(before["processed"]) == len(peer.odom),
                       proc)
    processed = int(v["processed"]) - int(before["processed"])
    dropped = int(v["dropped"]) - int(before["dropped"])
    assert dropped > 0 and processed + dropped == n
    assert float(v["latency_ms_max"]) >= 0 and "window_dropped" in v
    assert any(m.status[0].level == DiagnosticStatus.WARN and "dropped" in m.status[0].message for m in peer.diags)
    # the load policy is visible: the policy itself, and input vs processed rate
    assert v["drop_policy"].startswith("latest wins")
    rates = [{kv.key: kv.value for kv in m.status[0].values} for m in peer.diags]
    rates = [(float(r["input_rate_hz"]), float(r["processed_rate_hz"])) for r in rates
             if "input_rate_hz" in r]
    assert rates and all(i >= 0 and p >= 0 for i, p in rates)
    assert any(i > p for i, p in rates)          # a window in which the input outran it
    assert any("falling behind" in m.status[0].message for m in peer.diags)
    # Accepted scans still compose one after the other (pairing is over accepted scans).
    got = peer.odom_stamps()
    assert got == sorted(got) and set(got) <= set(stamps)
    peer.spin_until(lambda: len(peer.rel) == len(peer.pairs) == len(peer.odom) - 1, 5, proc,
                    "relative poses")
    assert_composes(peer.odom, peer.rel_by_newer(), [None] + list(range(len(peer.odom) - 1)))


def _set_parameters(peer, proc, ns, **values):
    """ros2 param set over DDS (the node's SetParameters service) -> the results, in order."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter

    client = peer.node.create_client(SetParameters, f"{ns}/registration_node/set_parameters")
    try:
        peer.spin_until(client.service_is_ready, 10, proc, "the parameter service")
        req = SetParameters.Request()
        req.parameters = [Parameter(k, value=v).to_parameter_msg() for k, v in values.items()]
        fut = client.call_async(req)
        peer.spin_until(fut.done, 10, proc, "set parameters")
        return fut.result().results
    finally:
        peer.node.destroy_client(client)


def test_live_covariance_and_path_parameters_take_effect_from_the_next_scan(main_node):
    """Issue 34: four more live parameters shown to act, over DDS, from the next scan:
    the floors of the published pose, twist and (refine none) relative covariances, and the
    length of the published path; then set back."""
    from regformer_ros.ros.node_config import PARAMETERS
    proc, peer, _log = main_node
    ns = peer.ns
    assert peer.reset(proc).success
    peer.clear()
    live = dict(pose_covariance_diagonal=[0.7] * 6, twist_covariance_diagonal=[3.0] * 6,
                relative_covariance_diagonal=[0.2] * 6, path_max_poses=2)
    try:
        assert all(r.successful for r in _set_parameters(peer, proc, ns, **live))
        stamps = [T0 + (300 + k) * DT for k in range(4)]
        lockstep(peer, proc, range(4), stamps)
        peer.spin_until(lambda: len(peer.rel) == len(peer.pairs) == 3, 5, proc, "pairs")
        peer.spin_until(lambda: peer.paths and stamp_to_ns(
            peer.paths[-1].poses[-1].header.stamp) == stamps[-1], 5, proc, "the path")
    finally:
        assert all(r.successful for r in _set_parameters(
            peer, proc, ns, **{k: PARAMETERS[k][0] for k in live}))
    for m in peer.odom:
        assert (np.diag(np.array(m.pose.covariance).reshape(6, 6)) >= 0.7 - 1e-12).all()
        assert (np.diag(np.array(m.twist.covariance).reshape(6, 6)) >= 3.0 - 1e-12).all()
    for m in peer.rel:       # the fallback 0.2, conjugated by the mount: at least 0.2
        d = np.diag(np.array(m.pose.covariance).reshape(6, 6))
        assert (d >= 0.2 * (1 - 1e-6)).all() and d.min() < 0.7, d
    assert len(peer.paths[-1].poses) == 2
    # the defaults are back: the next scan's covariances are the small accumulated ones
    peer.clear()
    lockstep(peer, proc, [4], [T0 + 304 * DT])
    assert np.diag(np.array(peer.odom[-1].pose.covariance).reshape(6, 6)).min() < 0.7


def test_live_stream_parameters_take_effect_from_the_next_scan(main_node):
    """Issue 34: on_frame_change, on_time_jump and time_jump_threshold set live over DDS act
    on the next clouds (a new frame id resets instead of being skipped; a 0.5 s step back
    resets once the threshold is 0.2 s, while it was skipped at the default 1 s); then set
    back."""
    from regformer_ros.ros.node_config import PARAMETERS
    proc, peer, _log = main_node
    ns = peer.ns
    assert peer.reset(proc).success
    peer.clear()
    base = T0 + 400 * DT
    lockstep(peer, proc, [0, 1], [base, base + DT])
    before = peer.fresh_diag(proc)
    # defaults: a 0.5 s step back is skipped (under the 1 s threshold), a new frame rejected
    peer.send(scan(2), base - 4 * DT)
    peer.send(scan(2), base + 2 * DT, frame="lidar_other")
    v = peer.wait_diag(lambda v: int(v["rejected_frame"]) > int(before["rejected_frame"])
                       and int(v["rejected_stamp"]) > int(before["rejected_stamp"]), proc)
    assert v["resets"] == before["resets"]
    live = dict(on_frame_change="reset", on_time_jump="reset", time_jump_threshold=0.2)
    try:
        assert all(r.successful for r in _set_parameters(peer, proc, ns, **live))
        peer.clear()
        peer.send(scan(3), base + 3 * DT, frame="lidar_other")      # resets, is scan 0
        peer.wait_odom(base + 3 * DT, proc)
        np.testing.assert_allclose(pose_msg_to_matrix(peer.odom[-1].pose.pose), np.eye(4),
                                   atol=1e-12)
        peer.send(scan(4), base - 2 * DT, frame="lidar_other")      # 0.5 s back: resets
        peer.wait_odom(base - 2 * DT, proc)
        v = peer.wait_diag(lambda v: int(v["resets"]) >= int(before["resets"]) + 2, proc)
    finally:
        assert all(r.successful for r in _set_parameters(
            peer, proc, ns, **{k: PARAMETERS[k][0] for k in live}))
    np.testing.assert_allclose(pose_msg_to_matrix(peer.odom[-1].pose.pose), np.eye(4),
                               atol=1e-12)
    assert int(v["resets"]) == int(before["resets"]) + 2
    assert peer.reset(proc).success


def test_gap2_lidar_frame_odometry_with_sim_time(ros_domain_id, weights, tmp_path, registrar):
    """gap 2, base_frame '' (odometry of the LiDAR frame), use_sim_time without /clock,
    best-effort input (the default), TF switched off. Odometry is tracked scan to scan (with
    refine none the network registers each scan against the previous one); the relative poses
    are the gap-2 pairs, each naming its two scans."""
    log = tmp_path / "gap2.log"
    ns = "/t_gap2"
    proc = start_node(log, ns, weights=str(weights), gap=2, refine="none", base_frame="", sensor="weights",
                      use_sim_time=True,
                      publish_tf=False, stats_interval=0.3, path_interval=0.0, torch_threads=1)
    peer = Peer(ros_domain_id, ns)
    try:
        peer.wait_ready(proc)
        n = 6
        stamps = [T0 + k * DT for k in range(n)]
        lockstep(peer, proc, range(n), stamps)
        peer.spin_until(lambda: len(peer.rel) == n - 1, 5, proc, "relative poses")
        # odometry: each scan tracked from the one before
        assert_composes(peer.odom, _tracked_steps(registrar, peer.odom, n),
                        [None] + list(range(n - 1)))
        targets = [None, 0, 0, 1, 2, 3]  # pairs: scan i with i - 2; the first ones with scan 0
        peer.spin_until(lambda: len(peer.pairs) == n - 1, 5, proc, "relative pose scans")
        assert assert_pairs_name_their_scans(peer, composes=False) == {
            stamps[k]: stamps[targets[k]] for k in range(1, n)}
        rel = {s: pose_msg_to_matrix(m.pose.pose) for s, m in peer.rel_by_newer().items()}
        for k in (1, 2, 4):
            T = registrar.register(scan(k), scan(targets[k])).transform
            np.testing.assert_allclose(rel[stamps[k]], T, atol=2e-5)
        for m in peer.odom:
            assert m.header.frame_id == "odom" and m.child_frame_id == FRAME
        assert all(m.header.frame_id == FRAME for m in peer.rel)
        # Stats run on the wall clock: they arrive with use_sim_time and no /clock at all.
        # (topics are not ordered against each other: a diagnostics message published before
        # the last pair can arrive after it)
        v = peer.wait_diag(lambda v: int(v["processed"]) == n
                           and int(v["pairs_published"]) == n - 1, proc)
        assert v["gap"] == "2"
        assert v["mount"] == "none needed"      # base_frame '': the LiDAR's own odometry
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    assert "publish_tf is false" in text


def _tracked_steps(registrar, odom_msgs, n):
    """The network's estimate of each scan against the one before, as relative-pose
    messages by the newer scan's stamp (what the odometry must compose with)."""
    out = {}
    for k in range(1, n):
        m = PoseWithCovarianceStamped()
        m.header.stamp = odom_msgs[k - 1].header.stamp
        set_pose(m.pose.pose, registrar.register(scan(k), scan(k - 1)).transform)
        out[stamp_to_ns(odom_msgs[k].header.stamp)] = m
    return out


@pytest.mark.parametrize("params, words", [
    (dict(gap=0), "gap must be an integer >= 1"),
    (dict(gap=1.5), "gap must be an integer >= 1"),
    (dict(qos_reliability="sometimes"), "qos_reliability must be best_effort or reliable"),
    (dict(extrinsic_rotation=[0.0, 1.0]), "needs 3 or 4 values"),
    (dict(extrinsic_rotation=[0.0, 0.0, 0.0, 0.0]), "quaternion is zero"),
    (dict(pose_covariance_diagonal=[1.0] * 5), "needs 6 values"),
    (dict(refine="icp"), "refine must be one of gicp, none"),
    (dict(on_reject="drop"), "on_reject must be separate or inflate or skip"),
    (dict(min_structure_inliers=1.5), "min_structure_inliers must be in"),
    (dict(twist_covariance_diagonal=[-1.0] * 6), "non-negative"),
    (dict(base_frame="", extrinsic_translation=[0.0, 0.0, 1.0]), "extrinsic is set"),
    (dict(base_frame="odom"), "both 'odom'"),
    (dict(sensor="hdl32"), "unknown sensor 'hdl32'"),
    (dict(sensor_fov=[10.0]), "sensor_fov needs 2 values"),
    (dict(publish_tf="yes"), "publish_tf must be true or false"),
    (dict(deskew_passes=3), "deskew_passes must be 1 or 2"),
    (dict(deskew_passes=0), "deskew_passes must be an integer >= 1"),
    (dict(weights="/nonexistent/w.pt"), "weight file not found"),
    (dict(heading="sideways"), "heading must be auto, off or an angle in degrees"),
])
def test_bad_parameters_are_refused_with_a_reason(ros_domain_id, weights, params, words):
    from rclpy.parameter import Parameter
    from regformer_ros.ros.node import RegistrationNode
    from regformer_ros.ros.node_config import ConfigError

    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    try:
        overrides = [Parameter("weights", value=str(weights))]
        overrides += [Parameter(k, value=v) for k, v in params.items()]
        with pytest.raises(ConfigError, match=words):
            RegistrationNode(context=ctx, parameter_overrides=overrides)
    finally:
        rclpy.try_shutdown(context=ctx)


def test_bad_parameters_exit_non_zero_with_one_fatal_line(ros_domain_id, tmp_path):
    log = tmp_path / "bad.log"
    proc = start_node(log, "/t_bad", weights=str(tmp_path / "missing.pt"))
    rc = proc.wait(60)
    text = log.read_text()
    assert rc == 1 and "Traceback" not in text, text
    fatal = [line for line in text.splitlines() if "FATAL" in line]
    assert len(fatal) == 1 and "weight file not found" in fatal[0], text


# ---------------------------------------------------------------------- files for ROS installs

def test_yaml_defaults_match_the_node_parameters():
    from regformer_ros.ros.node_config import PARAMETERS

    doc = yaml.safe_load((REPO / "config" / "registration_node.yaml").read_text())
    params = doc["/**"]["ros__parameters"]
    params.pop("use_sim_time")
    assert set(params) == set(PARAMETERS)
    for name, (default, _meaning) in PARAMETERS.items():
        assert params[name] == default, name
        assert type(params[name]) is type(default), name


def test_launch_file_compiles_and_uses_the_config():
    src = (REPO / "launch" / "registration.launch.py").read_text()
    compile(src, "registration.launch.py", "exec")
    assert "generate_launch_description" in src and "registration_node.yaml" in src
    assert "registration_node" in src and "use_sim_time" in src


def test_rviz_config_shows_cloud_odometry_and_path():
    doc = yaml.safe_load((REPO / "config" / "regformer.rviz").read_text())
    displays = doc["Visualization Manager"]["Displays"]
    by_class = {d["Class"]: d for d in displays}
    assert by_class["rviz_default_plugins/PointCloud2"]["Topic"]["Value"] == "/points"
    assert by_class["rviz_default_plugins/Odometry"]["Topic"]["Value"] == "/regformer/odometry"
    assert by_class["rviz_default_plugins/Path"]["Topic"]["Value"] == "/regformer/path"
    assert doc["Visualization Manager"]["Global Options"]["Fixed Frame"] == "odom"


# ------------------------------------------------------------- refinement, rejects, re-anchoring

def test_gicp_node_rejects_a_jump_to_another_town_and_reanchors(ros_domain_id, weights,
                                                                tmp_path):
    """refine gicp (the default) on simulated streets, every gap pair through the network
    lane (network every_pair: deterministic): accurate relative poses with a real covariance;
    a jump to another town (stamps continuing) is rejected (no relative pose, odometry with a
    >= 100x covariance), then tracking re-anchors in the new town."""
    from regformer_ros.data.simulate import SimConfig, Simulator

    towns = [Simulator(SimConfig(seed=s, frames=6)) for s in (5401, 5402)]
    clouds = [(t, i) for t in towns for i in range(6)]
    log = tmp_path / "gicp.log"
    ns = "/t_gicp"
    proc = start_node(log, ns, weights=str(weights), gap=1, qos_reliability="reliable",
                      qos_depth=50, stats_interval=0.3, torch_threads=1, warn_throttle=0.0,
                      network="every_pair")
    peer = Peer(ros_domain_id, ns)
    try:
        peer.wait_ready(proc)
        stamps = [T0 + k * DT for k in range(len(clouds))]
        for (town, i), s in zip(clouds, stamps):
            peer.send(town.scan(i), s)
            peer.wait_odom_or_prediction(s, proc, timeout=60)
        peer.spin_until(lambda: len(peer.rel) == 10 and len(peer.pairs) == 10, 10, proc,
                        "relative poses")
        v = peer.wait_diag(lambda v: int(v["processed"]) == 11
                           and int(v["pairs_answered"]) == 11, proc)
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    # on_reject separate: the rejected scan's prediction on its own topic, not on odometry
    jump = stamps[6]
    assert peer.odom_stamps() == stamps[:6] + stamps[7:]
    assert [stamp_to_ns(m.header.stamp) for m in peer.predicted] == [jump]
    rel = peer.rel_by_newer()
    assert jump not in rel and set(rel) == set(stamps[1:6] + stamps[7:])
    for k in list(range(1, 6)) + list(range(7, 12)):
        town, i = clouds[k]
        gt = town.pair_gt(i - 1, i)
        m = rel[stamps[k]]
        T = pose_msg_to_matrix(m.pose.pose)
        assert np.linalg.norm(T[:3, 3] - gt[:3, 3]) < 0.05, k
        cov = np.array(m.pose.covariance).reshape(6, 6)
        assert np.linalg.eigvalsh(cov).min() > 0 and np.sqrt(cov[0, 0]) < 0.1
    cov = [np.array(m.pose.covariance).reshape(6, 6) for m in peer.odom]
    predicted = np.array(peer.predicted[0].pose.covariance).reshape(6, 6)
    assert np.trace(predicted) >= 100 * np.trace(cov[5])
    assert int(v["rejected_verification"]) == 1 and int(v["reanchored"]) == 1
    # identity mount (the default) under base_link: WARN in the diagnostics, every message
    assert v["mount"] == "identity"
    assert all("LiDAR mount unknown" in m.status[0].message
               and m.status[0].level in (DiagnosticStatus.WARN, DiagnosticStatus.ERROR)
               for m in peer.diags[-3:])
    assert v["refine"] == "gicp" and float(v["last_pair_score"]) > 0.5
    assert float(v["last_track_score"]) > 0.5 and v["pairs_published"] == "10"
    # the last scan's stage split in each lane (what regformer bench prints)
    stages = {k: float(v[f"last_{k}"]) for k in (
        "decode_ms", "mount_ms", "clean_ms", "detect_ms", "deskew_ms", "track_preprocess_ms",
        "track_ms", "map_ms", "process_ms", "scan_ms")}
    pair = {k: float(v[f"last_pair_{k}"]) for k in (
        "projection_ms", "encoder_ms", "bat_heads_ms", "refine_preprocess_ms", "refine_ms",
        "lane_ms")}
    assert min(stages.values()) >= 0 and min(pair.values()) >= 0
    assert v["backend"] in ("eager", "aoti") and v["network"] == "every_pair"
    assert stages["track_ms"] > 0 and stages["scan_ms"] >= stages["process_ms"] >= stages["track_ms"]
    assert pair["encoder_ms"] > 0 and pair["bat_heads_ms"] > 0 and pair["refine_ms"] > 0
    assert pair["lane_ms"] >= pair["bat_heads_ms"] + pair["refine_ms"]
    assert "rejected by tracking" in text and "re-anchored" in text
    # re-anchored: the pair after the jump connects the rejected scan (the anchor) to the
    # next, not the last scan before the jump; the consumer reads that from the pair itself
    older = assert_pairs_name_their_scans(peer, composes=False)
    assert older[stamps[7]] == stamps[6]
    # the two lanes are two estimates of the same motion: the tracked odometry between the
    # two scans of each pair agrees with the pair within 2 cm
    odom = {stamp_to_ns(m.header.stamp): pose_msg_to_matrix(m.pose.pose) for m in peer.odom}
    for newer, old in older.items():
        if newer == stamps[7]:
            continue          # the anchor's odometry was a prediction
        T = pose_msg_to_matrix(rel[newer].pose.pose)
        assert np.linalg.norm((invert_transform(odom[old]) @ odom[newer] - T)[:3, 3]) < 0.02
    assert all(older[stamps[k]] == stamps[k - 1] for k in list(range(1, 6)) + list(range(8, 12)))
    # sensor auto: the simulated HDL-64E was recognised from its scan-line order
    assert "sensor detected: Velodyne HDL-64E S2 (KITTI) (preset hdl64e)" in text
    # identity mount (the default) under base_link: said once
    assert text.count("is the identity): the odometry of 'base_link' is the LiDAR's own") == 1
    assert v["sensor"].startswith("Velodyne HDL-64E")


# --------------------------------------------------------------------- time and sequence faults

def test_a_looping_bag_resets_a_gap_drops_the_prior_a_new_frame_resets(ros_domain_id, weights,
                                                                       tmp_path):
    """on_time_jump reset (default): stamps jumping back > 1 s restart the odometry at the
    identity; a several-second gap is logged and processed; on_frame_change reset: a new
    frame id restarts too. Small backward steps and duplicates are still skipped."""
    log = tmp_path / "faults.log"
    ns = "/t_faults"
    proc = start_node(log, ns, weights=str(weights), gap=1, refine="none",
                      qos_reliability="reliable", qos_depth=50, stats_interval=0.3,
                      torch_threads=1, warn_throttle=0.0, on_frame_change="reset")
    peer = Peer(ros_domain_id, ns)
    try:
        peer.wait_ready(proc)
        first = [T0 + k * NS for k in range(4)]                    # 1 Hz: 3 s of bag
        lockstep(peer, proc, range(4), first)                       # the bag, first pass
        for k in range(3):                                          # it loops: same stamps
            peer.send(scan(k), first[k])
            peer.spin_until(lambda: len(peer.odom) == 5 + k, 30, proc, "odometry after the loop")
        peer.send(scan(5), first[2] - DT // 2)                      # small step back: skipped
        gap = first[2] + 5 * NS
        lockstep(peer, proc, [3], [gap])                            # a 5 s gap
        lockstep(peer, proc, [4, 5], [gap + DT, gap + 2 * DT], frame="lidar_new")
        v = peer.wait_diag(lambda v: int(v["processed"]) == 10, proc)
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    stamps = peer.odom_stamps()
    assert stamps == first + first[:3] + [gap, gap + DT, gap + 2 * DT]
    poses = [pose_msg_to_matrix(m.pose.pose) for m in peer.odom]
    for k in (0, 4, 8):                       # each restart is at the identity
        np.testing.assert_allclose(poses[k], np.eye(4), atol=1e-12)
    assert not np.allclose(poses[7], np.eye(4), atol=1e-6)     # the gap did not reset
    assert peer.odom[9].child_frame_id == "base_link"
    assert int(v["resets"]) == 2 and int(v["rejected_stamp"]) == 1
    assert "stamps jumped back by 3.000 s" in text and "gap of 5.000 s" in text
    assert "frame id changed from 'velodyne' to 'lidar_new'" in text


def test_on_time_jump_reject_keeps_skipping_until_the_stamps_pass(ros_domain_id, weights,
                                                                 tmp_path):
    log = tmp_path / "reject.log"
    ns = "/t_tjreject"
    proc = start_node(log, ns, weights=str(weights), gap=1, refine="none",
                      qos_reliability="reliable", qos_depth=50, stats_interval=0.3,
                      torch_threads=1, warn_throttle=0.0, on_time_jump="reject")
    peer = Peer(ros_domain_id, ns)
    try:
        peer.wait_ready(proc)
        stamps = [T0 + k * 10 * DT for k in range(3)]              # 1 s apart
        lockstep(peer, proc, range(3), stamps)
        for k in range(3):
            peer.send(scan(k), stamps[k])                          # the loop: all skipped
        later = stamps[-1] + DT
        lockstep(peer, proc, [3], [later])
        v = peer.wait_diag(lambda v: int(v["processed"]) == 4, proc)
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    assert peer.odom_stamps() == stamps + [later]
    assert int(v["rejected_stamp"]) == 3 and int(v["resets"]) == 0


def test_an_outage_over_dds_never_jumps_back_grows_goes_silent_and_resumes(ros_domain_id,
                                                                          weights, tmp_path):
    """A 10 Hz stream (stamps) whose sensor is blinded for 2 s (20 unregistrable clouds)
    between simulated street scans: the published pose never moves back, its covariance never
    shrinks during the outage and is >= 100x the last verified one, the diagnostics report
    WARN then ERROR with the reason and the odometry falls silent after max_outage; tracking
    resumes within 3 scans after the outage."""
    from regformer_ros.data.simulate import SimConfig, Simulator

    town = Simulator(SimConfig(seed=5701, frames=30))
    rng = np.random.default_rng(5)
    blind = set(range(5, 25))
    clouds = [rng.uniform(-30, 30, (3000, 3)).astype(np.float32) if i in blind
              else town.scan(i) for i in range(30)]
    log = tmp_path / "outage.log"
    ns = "/t_outage"
    proc = start_node(log, ns, weights=str(weights), gap=1, qos_reliability="reliable",
                      qos_depth=50, stats_interval=0.2, torch_threads=1, warn_throttle=0.0,
                      max_outage=1.0, network="every_pair")
    peer = Peer(ros_domain_id, ns)
    levels = []
    peer.node.create_subscription(
        DiagnosticArray, f"{ns}/regformer/diagnostics",
        lambda m: levels.append((m.status[0].level, m.status[0].message)),
        QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE))
    stamps = [T0 + k * DT for k in range(30)]
    try:
        peer.wait_ready(proc)
        for k, (cloud, s) in enumerate(zip(clouds, stamps)):
            peer.send(cloud, s)

            def done(s=s, k=k):
                if s in peer.odom_stamps() or s in {stamp_to_ns(m.header.stamp)
                                                    for m in peer.predicted}:
                    return True
                v = diag_values(peer.diags[-1]) if peer.diags else {}
                return int(v.get("processed", 0)) + int(v.get("rejected_verification", 0)) \
                    >= k + 1
            peer.spin_until(done, 60, proc, f"scan {k} processed")
        peer.wait_diag(lambda v: int(v["processed"]) + int(v.get("rejected_verification", 0))
                       == 30, proc)
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    by_stamp = {stamp_to_ns(m.header.stamp): m for m in peer.odom}
    predicted = {stamp_to_ns(m.header.stamp): m for m in peer.predicted}
    # measurements and predictions on their own topics
    assert not any(stamps[k] in by_stamp for k in blind)
    assert set(predicted) <= {stamps[k] for k in blind}
    by_stamp.update(predicted)
    rel = set(peer.rel_by_newer())
    # verified before the outage, resumed within 3 scans after it
    assert all(stamps[k] in rel for k in range(1, 5))
    assert any(stamps[k] in rel for k in (25, 26, 27)), sorted(rel)
    assert not any(stamps[k] in rel for k in blind)
    # the pose never moves back along the drive (more than 0.5 m)
    published = [by_stamp[s] for s in stamps if s in by_stamp]
    x = [pose_msg_to_matrix(m.pose.pose)[:3, 3] for m in published]
    heading = town.pair_gt(0, 4)[:3, 3] / np.linalg.norm(town.pair_gt(0, 4)[:3, 3])
    along = np.array([p @ heading for p in x])
    assert (np.diff(along) > -0.5).all(), along
    # during the outage: published while inside max_outage, >= 100x, growing; then silent
    out = [by_stamp[stamps[k]] for k in sorted(blind) if stamps[k] in by_stamp]
    assert 5 <= len(out) <= 11, len(out)
    assert all(stamps[k] not in by_stamp for k in range(17, 25))
    tr = [np.trace(np.array(m.pose.covariance).reshape(6, 6)) for m in out]
    last_ok = np.trace(np.array(by_stamp[stamps[4]].pose.covariance).reshape(6, 6))
    assert min(tr) >= 100 * last_ok and (np.diff(tr) >= 0).all(), tr
    # ... in every direction: each message's covariance minus the one before is PSD
    cov = [np.array(m.pose.covariance).reshape(6, 6) for m in out]
    for a, b in zip(cov, cov[1:]):
        w = np.linalg.eigvalsh(b - a)
        assert w.min() >= -1e-9 * np.abs(w).max(), w
    # the diagnostics said so, with the reason, and recovered
    msgs = [m for lvl, m in levels if lvl != DiagnosticStatus.OK]
    assert any(lvl == DiagnosticStatus.ERROR and "no verified scan" in m and "silent" in m
               for lvl, m in levels), levels
    assert any(lvl == DiagnosticStatus.WARN and "no verified scan" in m for lvl, m in levels)
    assert "no verified scan" not in levels[-1][1] and msgs
    assert "no odometry published" in text


# ------------------------------------------------------------------- parameters while running

def _ring_cloud(sim, i):
    """A simulated scan as a Velodyne driver sends it: x y z intensity ring (the beam)."""
    pts = sim.scan(i)
    el = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
    ring = np.abs(el[:, None] - sim.elevations[None, :]).argmin(1)
    return np.c_[pts[:, :4], ring.astype(np.float32)]


def test_parameters_are_read_only_or_live_over_dds_and_the_ring_field_names_the_sensor(
        ros_domain_id, weights, tmp_path):
    """ros2 param set over DDS: a read-only parameter is refused with a reason, a bad live
    value is refused with the reason, a good live value changes the verification from the
    next scan (and back). sensor auto reads the clouds' ring field."""
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.protocol import sensor_preset

    sim = Simulator(SimConfig(seed=8021, frames=9, sensor=sensor_preset("vlp16")))
    log = tmp_path / "params.log"
    ns = "/t_params"
    proc = start_node(log, ns, weights=str(weights), gap=1, qos_reliability="reliable",
                      qos_depth=50, stats_interval=0.3, torch_threads=1, warn_throttle=0.0,
                      network="every_pair")
    peer = Peer(ros_domain_id, ns)
    client = peer.node.create_client(SetParameters, f"{ns}/registration_node/set_parameters")

    def set_param(name, value):
        req = SetParameters.Request()
        req.parameters = [Parameter(name, value=value).to_parameter_msg()]
        fut = client.call_async(req)
        peer.spin_until(fut.done, 10, proc, f"set {name}")
        return fut.result().results[0]

    fields = ("x", "y", "z", "intensity", "ring")
    try:
        peer.wait_ready(proc)
        peer.spin_until(client.service_is_ready, 10, proc, "the parameter service")
        stamps = [T0 + k * DT for k in range(9)]

        def send(k):
            peer.send_msg(encode(_ring_cloud(sim, k), FRAME, stamps[k], fields=fields))
            peer.wait_odom_or_prediction(stamps[k], proc, timeout=60)

        for k in range(3):
            send(k)
        r = set_param("gap", 3)
        assert not r.successful and "read-only" in r.reason
        r = set_param("max_outage", -1.0)
        assert not r.successful and "max_outage must be a number >= 0" in r.reason
        # 1 mm and no ring allowance (this is a VLP-16): nothing verifies any more; the
        # heading is live too (issue 34)
        for name, value in (("inlier_distance", 0.001), ("inlier_ring_share", 0.0),
                            ("heading", "124")):
            r = set_param(name, value)
            assert r.successful, r.reason
        assert not set_param("heading", "sideways").successful
        heading_live = peer.wait_diag(lambda v: v.get("heading_deg") == "124.0", proc)
        for k in range(3, 6):
            send(k)
        for name, value in (("inlier_distance", 0.3), ("inlier_ring_share", 0.5),
                            ("heading", "auto")):
            r = set_param(name, value)
            assert r.successful, r.reason
        for k in range(6, 9):
            send(k)
        # (topics are not ordered against each other: the last pair may follow its odometry)
        peer.spin_until(lambda: stamps[8] in peer.newer_stamps()
                        and len(peer.rel) == len(peer.pairs), 10, proc, "the last relative pose")
        v = peer.wait_diag(lambda v: int(v["processed"]) >= 6, proc)
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    rel = set(peer.rel_by_newer())
    assert rel.isdisjoint(stamps[3:6]), "pairs verified at a 1 mm inlier distance"
    assert {stamps[1], stamps[2]} <= rel and stamps[8] in rel
    assert int(v["rejected_verification"]) >= 3
    assert "parameters changed: inlier_distance=0.001" in text
    assert "sensor detected: Velodyne VLP-16 (Puck) (preset vlp16): 16 channels from the ring " \
           "field" in text
    assert heading_live["heading_decided"] == "true"
    assert "driving direction: +124.0 deg in the LiDAR frame (given)" in text
    assert "matched no preset" not in text


def test_a_lidar_that_matches_no_preset_is_warned_about_with_what_to_set(
        ros_domain_id, tmp_path):
    """Issue 34: sensor auto on a 50-channel LiDAR over +5 / -40 deg (no preset): the node
    says what it detected, WARNs that the network runs eagerly on a FOV measured from one
    cloud, and names the parameters that fix it; odometry goes on."""
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.model.projection import SensorConfig

    sim = Simulator(SimConfig(seed=5901, frames=3, sensor=SensorConfig(
        height=50, width=1024, fov_up_deg=5.0, fov_down_deg=-40.0)))
    log = tmp_path / "custom.log"
    ns = "/t_custom"
    proc = start_node(log, ns, weights="untrained", gap=1, qos_reliability="reliable",
                      network="off", stats_interval=0.3)
    peer = Peer(ros_domain_id, ns)
    try:
        peer.wait_ready(proc)
        stamps = [T0 + k * DT for k in range(3)]
        for k, s in enumerate(stamps):
            peer.send(sim.scan(k)[:, :3], s)
            peer.wait_odom(s, proc, timeout=60)
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    assert "sensor detected: a custom 50-channel sensor" in text
    warn = [line for line in text.splitlines() if "matched no preset" in line]
    assert len(warn) == 1 and "WARN" in warn[0], text
    assert "sensor:=NAME (" in warn[0] and "vlp16" in warn[0] and "sensor_fov" in warn[0]


def test_real_hdl32e_scans_with_no_parameters_give_verified_poses(ros_domain_id, tmp_path):
    """A user with an HDL-32E starts the node with no parameter at all (shipped weights,
    sensor auto, refine gicp) and feeds it the real frames of ../shared/data over DDS: the
    sensor is recognised, every scan is tracked and every pair is verified within 3 cm of the
    reference."""
    from regformer_ros.data.kitti import KittiSequence

    root = REPO.parent / "shared" / "data" / "hdl32e_frames0-7"
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    seq = KittiSequence(root, "00")
    log = tmp_path / "hdl32e.log"
    ns = "/t_hdl32e"
    proc = start_node(log, ns, qos_reliability="reliable", stats_interval=0.5)
    peer = Peer(ros_domain_id, ns)
    stamps = [T0 + k * DT for k in range(len(seq))]
    try:
        peer.wait_ready(proc, timeout=120)
        for k, s in enumerate(stamps):      # each after the last one's relative pose: the
            peer.send(seq.scan(k)[:, :3], s)  # network lane then answers every pair
            peer.wait_odom(s, proc, timeout=60)
            peer.spin_until(lambda: len(peer.rel) == len(peer.pairs) == k, 60, proc,
                            f"relative pose {k}")
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    assert "sensor detected: Velodyne HDL-32E (preset hdl32e)" in text
    rel = {s: pose_msg_to_matrix(m.pose.pose) for s, m in peer.rel_by_newer().items()}
    odom = {stamp_to_ns(m.header.stamp): pose_msg_to_matrix(m.pose.pose) for m in peer.odom}
    for k in range(1, len(seq)):
        err = invert_transform(seq.pair_gt(k - 1, k)) @ rel[stamps[k]]
        assert np.linalg.norm(err[:3, 3]) < 0.03, (k, err[:3, 3])
        err = invert_transform(seq.pair_gt(k - 1, k)) @ invert_transform(
            odom[stamps[k - 1]]) @ odom[stamps[k]]
        assert np.linalg.norm(err[:3, 3]) < 0.03, (k, err[:3, 3])
    assert "network lane ready" in text and "realtime" in text


def test_a_turned_lidar_gets_its_heading_measured_and_logged_over_dds(ros_domain_id, weights,
                                                                      tmp_path):
    """heading auto (the default): a LiDAR mounted turned by -110 deg drives at +110 deg in
    its own frame. The node measures that from the verified motion, says so once, and keeps
    publishing verified relative poses."""
    import re

    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.geometry import yaw_transform

    town = Simulator(SimConfig(seed=5403, frames=10))
    M = yaw_transform(110.0)
    log = tmp_path / "heading.log"
    ns = "/t_heading"
    proc = start_node(log, ns, weights=str(weights), gap=1, qos_reliability="reliable",
                      qos_depth=50, stats_interval=0.0, torch_threads=1)
    peer = Peer(ros_domain_id, ns)
    stamps = [T0 + k * DT for k in range(10)]
    try:
        peer.wait_ready(proc)
        for i, s in enumerate(stamps):
            peer.send((town.scan(i)[:, :3] @ M[:3, :3].T).astype(np.float32), s)
            peer.wait_odom(s, proc, timeout=60)
            peer.spin_until(lambda: len(peer.rel) == len(peer.pairs) == i, 60, proc,
                            f"relative pose {i}")
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    found = re.findall(r"driving direction ([+-][0-9.]+) deg in the LiDAR frame \(measured", text)
    assert len(found) == 1 and abs(float(found[0]) - 110.0) < 5.0, text
    assert "the network now sees the scans turned by" in text
    rel = {s: pose_msg_to_matrix(m.pose.pose) for s, m in peer.rel_by_newer().items()}
    for k in range(1, 10):
        gt = M @ town.pair_gt(k - 1, k) @ M.T
        assert np.linalg.norm(rel[stamps[k]][:3, 3] - gt[:3, 3]) < 0.05, k


def test_realtime_lanes_at_10_hz_odometry_for_every_scan_and_right_network_pairs(
        ros_domain_id, weights, tmp_path):
    """network realtime (the default): a simulated street streamed at 10 Hz, nothing waited
    for. The tracking lane publishes odometry for the scans it takes; the network lane, in its
    own process, answers the newest gap pair whenever it is free: the relative poses it
    publishes each name their two scans and are right, and the diagnostics count the pairs
    offered and answered."""
    import re

    from regformer_ros.data.simulate import SimConfig, Simulator

    town = Simulator(SimConfig(seed=5405, frames=30))
    log = tmp_path / "realtime.log"
    ns = "/t_realtime"
    proc = start_node(log, ns, weights=str(weights), gap=2, qos_reliability="reliable",
                      qos_depth=50, stats_interval=0.5, torch_threads=1)
    peer = Peer(ros_domain_id, ns)
    stamps = [T0 + k * DT for k in range(30)]
    try:
        peer.wait_ready(proc)
        t0 = peer.node.get_clock().now().nanoseconds
        for k, s in enumerate(stamps):
            peer.send(town.scan(k), s)
            peer.ros.spin_until(lambda: peer.node.get_clock().now().nanoseconds - t0
                                >= (k + 1) * DT, 1.0, step=0.005)
        v = peer.wait_diag(lambda v: int(v["pairs_answered"]) >= 1
                           and int(v["processed"]) + int(v["dropped"]) >= 25, proc, timeout=30)
        peer.ros.spin_until(lambda: False, 2.0, step=0.02)
        v = diag_values(peer.diags[-1])
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    assert re.search(r"network lane ready \(pid \d+", text) and v["network"] == "realtime"
    assert v["network_lane_alive"] == "true"
    processed = int(v["processed"])
    assert processed == len(peer.odom) and processed >= 20, v
    # every scan tracking took closed a gap pair; the lane answered some of them, latest wins
    assert int(v["pairs_offered"]) == processed - 1
    answered, published = int(v["pairs_answered"]), int(v["pairs_published"])
    assert 1 <= published <= answered <= processed - 1
    assert int(v["pairs_dropped"]) + answered <= int(v["pairs_offered"]) + 1
    assert len(peer.rel) == published == len(peer.pairs)
    older = assert_pairs_name_their_scans(peer, composes=False)
    index = {s: k for k, s in enumerate(stamps)}
    for newer, m in peer.rel_by_newer().items():
        i, j = index[older[newer]], index[newer]
        assert j - i == 2 or i == 0, (i, j)        # the gap (the first scans: with scan 0)
        gt = town.pair_gt(i, j)
        T = pose_msg_to_matrix(m.pose.pose)
        assert np.linalg.norm(T[:3, 3] - gt[:3, 3]) < 0.05, (i, j)
    assert 0.0 < float(v["pair_share"]) <= 1.0
    assert any(float(diag_values(d).get("pair_lag_ms_median", 0)) > 0 for d in peer.diags)


class LateTF:
    """The tf2_ros ``Buffer`` calls the node makes (tf2_ros exists as no wheel here): no
    transform until ``arrive()``, then ``mount`` (4, 4) as a real
    geometry_msgs/TransformStamped."""

    def __init__(self, mount):
        self.mount, self.ready = np.asarray(mount, dtype=float), False

    def arrive(self):
        self.ready = True

    def can_transform(self, target, source, when):
        return self.ready

    def lookup_transform(self, target, source, when):
        from geometry_msgs.msg import TransformStamped
        from regformer_ros.ros.msgconv import pose_fields
        t = TransformStamped()
        t.header.frame_id, t.child_frame_id = target, source
        (x, y, z), (qx, qy, qz, qw) = pose_fields(self.mount)
        tr, rot = t.transform.translation, t.transform.rotation
        tr.x, tr.y, tr.z = x, y, z
        rot.x, rot.y, rot.z, rot.w = qx, qy, qz, qw
        return t


def test_a_late_tf_mount_is_waited_for_warned_and_restarts_odometry_in_the_base_frame(
        ros_domain_id, weights):
    """Item 3 of issue 34: tf_timeout passes with no mount: the node runs on the identity
    mount (odometry = the LiDAR's own motion) and says so in the diagnostics; the mount
    arriving in TF later restarts the odometry, now in the base frame (the LiDAR is turned
    90 deg: its +x motion becomes the base's +y)."""
    import threading
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.ros.node import RegistrationNode

    town = Simulator(SimConfig(seed=5403, frames=60))
    ns = "/t_late_tf"
    E = extrinsic_matrix(EXT_T, EXT_R)
    tf = LateTF(E)
    ctx = Context()
    rclpy.init(context=ctx, domain_id=ros_domain_id)
    params = dict(weights=str(weights), gap=1, sensor="weights", network="off", qos_reliability="reliable", qos_depth=100,
                  stats_interval=0.2, tf_timeout=0.4, odom_frame="odom_t",
                  base_frame="base_t", warn_throttle=0.0, torch_threads=1)
    node = RegistrationNode(tf_buffer=tf, context=ctx, namespace=ns,
                            parameter_overrides=[Parameter(k, value=v)
                                                 for k, v in params.items()])
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    peer = Peer(ros_domain_id, ns)
    try:
        peer.wait_ready(None)
        i = 0

        def send_until(pred, what, most=30):
            nonlocal i
            for _ in range(most):
                peer.send(town.scan(i), T0 + i * DT)
                i += 1
                peer.ros.spin_until(lambda: False, 0.1, step=0.02)
                if pred():
                    return
            pytest.fail(f"no {what} after {most} clouds")

        def mount_diag(want):
            d = [diag_values(m) for m in peer.diags[-3:]]
            return any(v.get("mount") == want for v in d)

        send_until(lambda: len(peer.odom) >= 5 and mount_diag("identity (waiting for TF)"),
                   "odometry on the identity mount")
        status = peer.diags[-1].status[0]
        assert status.level == DiagnosticStatus.WARN and "not in TF yet" in status.message
        assert node.stats.snapshot(False).rejected_by_kind.get("tf", 0) >= 1         # clouds before tf_timeout
        before = pose_msg_to_matrix(peer.odom[-1].pose.pose)
        assert abs(before[0, 3]) > 3 * abs(before[1, 3])     # the LiDAR's own +x motion
        tf.arrive()
        n_before = len(peer.odom)
        send_until(lambda: mount_diag("tf") and len(peer.odom) >= n_before + 6,
                   "odometry with the TF mount")
        assert node.n_resets == 1
        after = [pose_msg_to_matrix(m.pose.pose) for m in peer.odom[n_before:]]
        restarted = [k for k, P in enumerate(after) if np.allclose(P, np.eye(4), atol=1e-6)]
        assert restarted, "no odometry restarted at the identity after the mount arrived"
        last = after[-1]
        assert abs(last[1, 3]) > 3 * abs(last[0, 3]) and last[1, 3] > 1.0   # base +y
        assert diag_values(peer.diags[-1]).get("mount") == "tf"
    finally:
        peer.close()
        ex.shutdown()
        node.close()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)


#: issue 34: live verifier parameters over DDS on a plain simulated street, each setting
#: (applied to the defaults, then restored) -> whether tracking then refuses the next scan.
#: The pairs of settings show both parameters act: the inlier distance only bites once the
#: sparse-sensor growth (inlier_ring_share) is off, the free-space bound only once no
#: sector is trimmed, the inlier fraction bound only once the distance is tight.
VERIFIER_CASES = [
    ({"max_sigma_m": 1e-7}, True),
    ({"max_sigma_deg": 1e-7}, True),
    ({"min_constraint_share": 1 / 3}, True),
    ({"inlier_distance": 1e-4}, False),
    ({"inlier_ring_share": 0.0}, False),
    ({"inlier_distance": 1e-4, "inlier_ring_share": 0.0}, True),
    ({"inlier_distance": 0.1, "inlier_ring_share": 0.0}, False),
    ({"inlier_distance": 0.1, "inlier_ring_share": 0.0, "min_structure_inliers": 0.6}, True),
    ({"max_free_space": 0.0}, False),
    ({"max_free_space": 0.0, "free_space_trim_sectors": 0}, True),
]


def test_live_verifier_parameters_change_what_tracking_refuses_over_dds(
        ros_domain_id, weights, tmp_path):
    """Issue 34, item 6: the verifier's live parameters act from the next scan (set and
    restored over DDS). max_slide_gain and area_waiver_share only act on weakly
    constrained pairs of the network lane, tilt_floor_share on its pair covariances: the
    tests of the refiner show those (test_refine.py); they reach it the same way."""
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.ros.node_config import PARAMETERS

    town = Simulator(SimConfig(seed=5404, frames=5 + 2 * len(VERIFIER_CASES)))
    log = tmp_path / "verifier.log"
    ns = "/t_live_verifier"
    proc = start_node(log, ns, weights=str(weights), gap=1, network="off",
                      qos_reliability="reliable", qos_depth=50, stats_interval=0.3,
                      warn_throttle=0.0, max_outage=30.0)
    peer = Peer(ros_domain_id, ns)
    outcome = []
    try:
        peer.wait_ready(proc)
        i = 0

        def step():
            nonlocal i
            s = T0 + i * DT
            peer.send(town.scan(i), s)
            peer.wait_odom_or_prediction(s, proc, timeout=60)
            i += 1
            return s in peer.odom_stamps()

        assert step() and step()
        for settings, _ in VERIFIER_CASES:
            res = _set_parameters(peer, proc, ns, **settings)
            assert all(r.successful for r in res), (settings, [r.reason for r in res])
            refused = not step()
            res = _set_parameters(peer, proc, ns, **{k: PARAMETERS[k][0] for k in settings})
            assert all(r.successful for r in res)
            outcome.append((refused, step()))
        # on_reject and max_outage, live: a refused scan's prediction on regformer/odometry
        # (inflate) with a covariance >= 100x the verified one's ...
        verified_cov = np.array(peer.odom[-1].pose.covariance).reshape(6, 6)
        assert all(r.successful for r in _set_parameters(
            peer, proc, ns, max_sigma_m=1e-7, on_reject="inflate"))
        s = T0 + i * DT                     # published on odometry although refused (it is on
        peer.send(town.scan(i), s)          # odometry_predicted too: wait for odometry itself)
        i += 1
        peer.wait_odom(s, proc, timeout=60)
        inflated = np.array(peer.odom[-1].pose.covariance).reshape(6, 6)
        # its pose covariance: the last verified one plus the inflated step (100x the last
        # verified step's, which is far smaller than the pose's)
        assert np.trace(inflated) > 1.05 * np.trace(verified_cov) > 0
        # ... and nothing at all once the outage is longer than max_outage
        assert all(r.successful for r in _set_parameters(peer, proc, ns, max_outage=0.05))
        s = T0 + i * DT
        n_pred = len(peer.predicted)
        peer.send(town.scan(i), s)
        i += 1
        peer.wait_diag(lambda v: float(v["outage_s"]) >= 0.15, proc)   # that scan, refused
        assert peer.diags[-1].status[0].level == DiagnosticStatus.ERROR
        assert s not in peer.odom_stamps() and len(peer.predicted) == n_pred
    finally:
        peer.close()
        rc, text = stop_node(proc, log)
    assert rc == 0, text
    want = [(refuses, True) for _, refuses in VERIFIER_CASES]   # restored: accepted again
    assert outcome == want, [(c, o) for c, o in zip(VERIFIER_CASES, outcome)]
