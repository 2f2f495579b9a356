"""Unit tests of the ROS-free odometry core (regformer_ros.odometry.odometry).

The register function is injected: scans carry their index in their coordinates and the
function returns the ground-truth motion between the two scans it is given, so the pairing,
accumulation, conjugation and twist arithmetic are checked against known answers.
"""
import math
import threading
import time

import numpy as np
import pytest
from scipy.linalg import expm

from regformer_ros.geometry import euler_to_matrix, invert_transform, make_transform
from regformer_ros.geometry import (check_transform, conjugate, extrinsic_matrix, se3_exp,
                                    se3_log, twist_from_relative)
from regformer_ros.odometry.odometry import (Odometry, PairBuffer, ScanRejected, frame_problem,
                                             stamp_problem)
from regformer_ros.odometry.slot import LatestSlot
from regformer_ros.odometry.stats import Stats

NS = 1_000_000_000
DT_NS = 100_000_000  # 10 Hz


def hat(xi):
    v, w = xi[:3], xi[3:]
    M = np.zeros((4, 4))
    M[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    M[:3, 3] = v
    return M


def trajectory(n, seed=0):
    """(n, 4, 4) LiDAR poses, identity first, with turns and pitch/roll."""
    rng = np.random.default_rng(seed)
    poses = [np.eye(4)]
    for _ in range(n - 1):
        xi = np.concatenate([rng.normal([1.0, 0.0, 0.0], 0.2), rng.normal(0, 0.05, 3)])
        poses.append(poses[-1] @ expm(hat(xi)))
    return np.stack(poses)


def scan(i, n=20):
    """A fake scan whose coordinates encode its index."""
    return np.full((n, 3), float(i), dtype=np.float32)


class GroundTruth:
    """register(source, target) -> the true T_ts = P_target^-1 P_source; records the calls."""

    def __init__(self, poses):
        self.poses = poses
        self.calls = []

    def __call__(self, source, target):
        i, j = int(source[0, 0]), int(target[0, 0])
        self.calls.append((i, j))
        return invert_transform(self.poses[j]) @ self.poses[i]


def run(odo, idx, t0_ns=5 * NS):
    return [odo.process(scan(i), t0_ns + i * DT_NS, "velodyne") for i in idx]


# ------------------------------------------------------------------------------ pairing / poses

def test_gap1_pairs_consecutive_scans_and_recovers_the_trajectory():
    P = trajectory(8)
    gt = GroundTruth(P)
    steps = run(Odometry(gt, gap=1), range(8))
    assert [s.target_index for s in steps] == [None, 0, 1, 2, 3, 4, 5, 6]
    assert gt.calls == [(i, i - 1) for i in range(1, 8)]  # source = newer, target = older
    for i, s in enumerate(steps):
        np.testing.assert_allclose(s.pose, P[i], atol=1e-9)
        assert s.index == i and s.stamp_ns == 5 * NS + i * DT_NS
    assert steps[0].relative is None and steps[0].dt_s is None
    np.testing.assert_array_equal(steps[0].twist, np.zeros(6))


@pytest.mark.parametrize("gap", [2, 3, 10])
def test_gap_pairs_with_scan_gap_before_and_first_scans_with_the_oldest(gap):
    """Tracking registers every scan against the previous one; the network lane's jobs pair
    scan i with scan i - gap (the first scans with scan 0), and their answers compose with
    the tracked poses: pose_i = pose_{i - gap} @ relative."""
    from regformer_ros.odometry.lanes import NetworkLane

    n = 3 * gap + 2
    P = trajectory(n, seed=gap)
    gt = GroundTruth(P)
    odo = Odometry(gt, gap=gap)
    lane = NetworkLane(odo.pipeline)
    steps, pairs, tracked = [], [], []
    for i in range(n):
        before = len(gt.calls)
        s = odo.process(scan(i), 5 * NS + i * DT_NS, "velodyne")
        tracked += gt.calls[before:]
        steps.append(s)
        if s.job is not None:
            pairs.append(odo.apply(s.job, lane.register(s.job)))
    assert [s.target_index for s in steps] == [None] + list(range(n - 1))
    assert steps[0].job is None
    assert [p.target_index for p in pairs] == [max(0, i - gap) for i in range(1, n)]
    assert [p.source_index for p in pairs] == list(range(1, n))
    for i, s in enumerate(steps):
        np.testing.assert_allclose(s.pose, P[i], atol=1e-9)
    for p in pairs:
        assert p.accepted and not p.reanchored
        # The published rule: pose_source = pose_target @ relative.
        np.testing.assert_allclose(steps[p.source_index].pose,
                                   steps[p.target_index].pose @ p.relative, atol=1e-9)
        assert p.dt_s == pytest.approx((p.source_index - p.target_index) * 0.1)
    # the tracking lane's own registrations: consecutive scans only
    assert tracked == [(i, i - 1) for i in range(1, n)]
    assert odo.n_pairs == odo.n_pairs_accepted == n - 1


def test_pair_buffer_is_bounded_by_gap():
    buf = PairBuffer(3)
    assert buf.target() is None
    from regformer_ros.odometry.odometry import Frame
    from regformer_ros.registration.pipeline import Scan
    for i in range(10):
        buf.push(Frame(i, Scan(scan(i), i, "f"), np.eye(4), np.zeros((6, 6))))
        assert len(buf) == min(i + 1, 3)
    assert [f.index for f in buf.frames()] == [7, 8, 9] and buf.target().index == 7
    with pytest.raises(ValueError):
        PairBuffer(0)
    with pytest.raises(ValueError):
        PairBuffer(1.5)


def test_extrinsic_conjugation_reports_the_base_trajectory():
    """A base trajectory B and a LiDAR mounted with E: the LiDAR sees E^-1 B E."""
    E = extrinsic_matrix([1.2, -0.3, 1.8], [0.02, -0.05, math.pi / 2])
    B = trajectory(6, seed=3)
    P_lidar = invert_transform(E) @ B @ E  # LiDAR poses relative to LiDAR at scan 0
    gt = GroundTruth(P_lidar)
    steps = run(Odometry(gt, gap=1, extrinsic=E), range(6))
    for i, s in enumerate(steps):
        np.testing.assert_allclose(s.pose, B[i], atol=1e-9)
        np.testing.assert_allclose(s.pose_lidar, P_lidar[i], atol=1e-9)
        if i:
            np.testing.assert_allclose(s.relative, invert_transform(B[i - 1]) @ B[i], atol=1e-9)
            np.testing.assert_allclose(s.relative, conjugate(s.relative_lidar, E), atol=1e-12)
    # The wrong conjugation (E^-1 T E) would not give B: the test can tell the two apart.
    wrong = invert_transform(E) @ P_lidar[3] @ E
    assert np.abs(wrong - B[3]).max() > 0.1


def test_twist_of_a_base_driving_forward_with_a_rotated_lidar():
    """Base drives x at 2 m/s and yaws at 0.1 rad/s; the LiDAR is yawed 90 deg and offset."""
    E = extrinsic_matrix([0.5, 0.2, 1.5], [0.0, 0.0, math.pi / 2])
    xi = np.array([2.0, 0.0, 0.0, 0.0, 0.0, 0.1])
    B = np.stack([expm(hat(xi) * 0.1 * i) for i in range(4)])
    gt = GroundTruth(invert_transform(E) @ B @ E)
    steps = run(Odometry(gt, gap=1, extrinsic=E), range(4))
    for s in steps[1:]:
        np.testing.assert_allclose(s.twist, xi, atol=1e-9)
    # In the LiDAR frame the same motion has a different twist: conjugation matters.
    lidar_twist = twist_from_relative(steps[1].relative_lidar, 0.1)
    assert abs(lidar_twist[0] - 2.0) > 0.5


def test_twist_uses_the_stamp_difference_over_the_gap():
    xi = np.array([1.0, 0.5, 0.0, 0.0, 0.02, -0.3])
    P = np.stack([expm(hat(xi) * 0.1 * i) for i in range(7)])
    steps = run(Odometry(GroundTruth(P), gap=3), range(7))
    for s in steps[1:]:
        np.testing.assert_allclose(s.twist, xi, atol=1e-9)


@pytest.mark.parametrize("xi", [
    [0.3, -0.2, 0.1, 0.0, 0.0, 0.0],          # pure translation
    [0.0, 0.0, 0.0, 0.4, -0.1, 0.2],          # pure rotation
    [1.0, 2.0, -0.5, 0.3, 0.2, -0.6],         # screw motion
    [0.1, 0.0, 0.0, 0.0, 0.0, math.pi - 1e-6],  # close to pi
    [1e-9, 0.0, 0.0, 1e-9, 0.0, 0.0],         # close to identity
])
def test_se3_log_inverts_the_exponential(xi):
    xi = np.array(xi)
    np.testing.assert_allclose(se3_log(expm(hat(xi))), xi, atol=1e-7)
    np.testing.assert_allclose(twist_from_relative(expm(hat(xi)), 0.5), xi / 0.5, atol=1e-6)
    with pytest.raises(ValueError):
        twist_from_relative(np.eye(4), 0.0)


# ------------------------------------------------------------------------ rejections and reset

def test_duplicate_and_backwards_stamps_are_rejected_without_changing_state():
    P = trajectory(4)
    odo = Odometry(GroundTruth(P), gap=1)
    odo.process(scan(0), 10 * NS, "l")
    odo.process(scan(1), 10 * NS + DT_NS, "l")
    pose = odo.pose.copy()
    with pytest.raises(ScanRejected) as dup:
        odo.process(scan(2), 10 * NS + DT_NS, "l")
    assert dup.value.kind == "stamp" and "duplicate" in str(dup.value)
    with pytest.raises(ScanRejected) as back:
        odo.process(scan(2), 10 * NS, "l")
    assert back.value.kind == "stamp" and "backwards by 100.000 ms" in str(back.value)
    assert odo.n_frames == 2 and np.array_equal(odo.pose, pose)
    s = odo.process(scan(2), 10 * NS + 2 * DT_NS, "l")
    assert s.index == 2 and s.target_index == 1
    np.testing.assert_allclose(s.pose, P[2], atol=1e-9)


def test_frame_change_is_rejected_until_reset():
    odo = Odometry(GroundTruth(trajectory(3)), gap=1)
    odo.process(scan(0), NS, "velodyne")
    with pytest.raises(ScanRejected) as exc:
        odo.process(scan(1), 2 * NS, "os_sensor")
    assert exc.value.kind == "frame" and "'velodyne' to 'os_sensor'" in str(exc.value)
    odo.reset()
    s = odo.process(scan(1), 2 * NS, "os_sensor")
    assert s.index == 0 and s.target_index is None and np.array_equal(s.pose, np.eye(4))


def test_reset_restarts_at_identity_and_accepts_earlier_stamps():
    P = trajectory(6)
    gt = GroundTruth(P)
    odo = Odometry(gt, gap=2)
    run(odo, range(4))
    assert not np.allclose(odo.pose, np.eye(4))
    odo.reset()
    assert odo.n_frames == 0 and len(odo.buffer) == 0 and np.array_equal(odo.pose, np.eye(4))
    gt.calls.clear()
    s0 = odo.process(scan(4), NS, "velodyne")  # earlier than before the reset: fine now
    s1 = odo.process(scan(5), NS + DT_NS, "velodyne")
    assert (s0.index, s0.target_index, s1.index, s1.target_index) == (0, None, 1, 0)
    assert gt.calls == [(5, 4)]
    np.testing.assert_allclose(s1.pose, invert_transform(P[4]) @ P[5], atol=1e-9)


def test_failed_registration_rejects_the_scan_and_keeps_the_pairing():
    P = trajectory(5)
    gt = GroundTruth(P)
    fail = {3}

    def register(src, tgt):
        if int(src[0, 0]) in fail:
            raise ValueError("source: 12 usable points, fewer than min_points=100")
        return gt(src, tgt)

    odo = Odometry(register, gap=1)
    odo.process(scan(0), NS, "l")
    odo.process(scan(1), NS + DT_NS, "l")
    odo.process(scan(2), NS + 2 * DT_NS, "l")
    with pytest.raises(ScanRejected) as exc:
        odo.process(scan(3), NS + 3 * DT_NS, "l")
    assert exc.value.kind == "registration" and "min_points" in str(exc.value)
    s = odo.process(scan(4), NS + 4 * DT_NS, "l")
    assert s.index == 3 and s.target_index == 2  # paired with the last ACCEPTED scan
    np.testing.assert_allclose(s.pose, P[4], atol=1e-9)


@pytest.mark.parametrize("bad, words", [
    (np.full((4, 4), np.nan), "non-finite"),
    (np.diag([2.0, 1.0, 1.0, 1.0]), "orthonormal"),
    (np.diag([-1.0, 1.0, 1.0, 1.0]), "orthonormal"),
    (np.eye(3), "shape"),
])
def test_garbage_transforms_are_never_accumulated(bad, words):
    odo = Odometry(lambda s, t: bad, gap=1)
    odo.process(scan(0), NS, "l")
    with pytest.raises(ScanRejected) as exc:
        odo.process(scan(1), 2 * NS, "l")
    assert words in str(exc.value) and odo.n_frames == 1
    assert np.array_equal(odo.pose, np.eye(4))


def test_prepare_rejects_bad_scans_even_the_first():
    def prepare(points):
        pts = points[np.isfinite(points).all(1)]
        if len(pts) < 10:
            raise ValueError(f"{len(pts)} usable points, fewer than min_points=10")
        return pts

    odo = Odometry(GroundTruth(trajectory(3)), gap=1, prepare=prepare)
    nan_scan = scan(0)
    nan_scan[5:] = np.nan
    with pytest.raises(ScanRejected) as exc:
        odo.process(nan_scan, NS, "l")
    assert exc.value.kind == "points" and odo.n_frames == 0
    s = odo.process(scan(0), NS, "l")
    assert s.index == 0 and len(odo.buffer.target().points) == 20


def test_results_with_a_transform_attribute_are_accepted():
    class Result:
        def __init__(self, T):
            self.transform = T

    P = trajectory(2)
    odo = Odometry(lambda s, t: Result(invert_transform(P[0]) @ P[1]), gap=1)
    odo.process(scan(0), NS, "l")
    s = odo.process(scan(1), 2 * NS, "l")
    np.testing.assert_allclose(s.pose, P[1], atol=1e-9)
    assert isinstance(s.info, Result)


def test_long_runs_keep_the_rotation_orthonormal():
    R = euler_to_matrix(0.01, -0.02, 0.03) + 1e-7  # slightly off SO(3), like float32 output
    T = make_transform(R, [1.0, 0.0, 0.0])
    odo = Odometry(lambda s, t: T, gap=1)
    for i in range(2000):
        odo.process(scan(i), NS + i * DT_NS, "l")
    R_acc = odo.pose[:3, :3]
    assert np.abs(R_acc.T @ R_acc - np.eye(3)).max() < 1e-12


# ----------------------------------------------------------------------------------- helpers

def test_stamp_and_frame_problems():
    assert stamp_problem(None, 5) is None and stamp_problem(4, 5) is None
    assert "duplicate" in stamp_problem(5, 5)
    assert "backwards" in stamp_problem(6, 5)
    assert frame_problem(None, "a") is None and frame_problem("a", "a") is None
    assert "changed" in frame_problem("a", "b")


def test_extrinsic_from_rpy_and_quaternion_agree():
    rpy = [0.1, -0.2, 0.7]
    E1 = extrinsic_matrix([1, 2, 3], rpy)
    # The same rotation as a quaternion (x, y, z, w), built from its own rotation vector.
    from regformer_ros.geometry import matrix_to_quat_np
    w, x, y, z = matrix_to_quat_np(euler_to_matrix(*rpy))
    E2 = extrinsic_matrix([1, 2, 3], [2 * x, 2 * y, 2 * z, 2 * w])  # unnormalised on purpose
    np.testing.assert_allclose(E1, E2, atol=1e-12)
    np.testing.assert_allclose(E1[:3, 3], [1, 2, 3])
    assert check_transform(E1) is None
    for t, r in [([0, 0], [0, 0, 0]), ([0, 0, 0], [0, 0]), ([0, 0, 0], [0, 0, 0, 0]),
                 ([0, np.nan, 0], [0, 0, 0])]:
        with pytest.raises(ValueError):
            extrinsic_matrix(t, r)
    with pytest.raises(ValueError):
        Odometry(lambda s, t: np.eye(4), extrinsic=np.diag([1.0, 1.0, 2.0, 1.0]))


# ------------------------------------------------------------------------------- drop policy

def test_latest_slot_keeps_the_newest_and_counts_drops():
    slot = LatestSlot(1)
    assert slot.put("a") is None
    assert slot.put("b") == "a"
    assert slot.put("c") == "b"
    assert slot.dropped == 2 and len(slot) == 1 and slot.put_count == 3
    assert slot.get(timeout=0) == "c"
    assert slot.get(timeout=0.01) is None
    slot2 = LatestSlot(2)
    for x in "abcd":
        slot2.put(x)
    assert [slot2.get(0), slot2.get(0)] == ["c", "d"] and slot2.dropped == 2
    slot2.put("e")
    assert slot2.clear() == 1 and slot2.dropped == 2
    with pytest.raises(ValueError):
        LatestSlot(0)


def test_latest_slot_close_wakes_a_waiting_consumer():
    slot = LatestSlot(1)
    got = []
    t = threading.Thread(target=lambda: got.append(slot.get()))
    t.start()
    time.sleep(0.05)  # most likely blocked in get() by now; if not, get() on a closed
    slot.close()      # empty slot returns None at once: the assertions hold either way
    t.join(2.0)
    assert not t.is_alive() and got == [None]
    with pytest.raises(RuntimeError):
        slot.put(1)


def test_slow_consumer_gets_the_newest_items_and_the_queue_stays_bounded():
    slot = LatestSlot(1)
    consumed, sizes = [], []
    done = threading.Event()

    def consumer():
        while True:
            item = slot.get(timeout=0.5)
            if item is None:
                if done.is_set():
                    return
                continue
            consumed.append(item)
            time.sleep(0.01)  # slower than the producer

    t = threading.Thread(target=consumer)
    t.start()
    for i in range(200):
        slot.put(i)
        sizes.append(len(slot))
        time.sleep(0.001)
    done.set()
    t.join(5.0)
    assert max(sizes) <= 1
    assert len(consumed) + slot.dropped == 200
    assert slot.dropped > 0 and consumed == sorted(consumed)
    assert consumed[-1] == 199  # the last item is never dropped


def test_stats_counts_and_windows():
    now = [100.0]
    st = Stats(clock=lambda: now[0])
    for _ in range(5):
        st.add_received()
    st.add_dropped(2)
    st.add_rejected("stamp")
    st.add_processed(120.0, 100.0)
    st.add_processed(80.0, None)
    now[0] = 102.0
    snap = st.snapshot()
    assert (snap.received, snap.processed, snap.dropped, snap.rejected) == (5, 2, 2, 1)
    assert snap.rejected_by_kind["stamp"] == 1 and snap.drop_rate == pytest.approx(0.4)
    assert snap.latency_ms_mean == pytest.approx(100.0) and snap.latency_ms_max == 120.0
    assert snap.registration_ms_mean == pytest.approx(100.0) and snap.window_s == 2.0
    assert "dropped 2 (40.0%)" in snap.summary()
    later = st.snapshot()
    assert later.window_processed == 0 and later.processed == 2 and later.latency_ms_mean == 0


# --------------------------------------------------------------------------- real registrar

def test_odometry_over_the_real_registrar_on_a_small_sensor():
    """The real network (untrained, small image) plugged in: types and bookkeeping line up."""
    from regformer_ros.protocol import sensor_preset
    from regformer_ros.registration.registrar import Registrar, RegistrationResult

    reg = Registrar.load(None, sensor=sensor_preset("vlp16", width=256), min_points=50)
    rng = np.random.default_rng(0)
    world = rng.uniform([-30, -30, -2], [30, 30, 3], (3000, 3))
    odo = Odometry(reg.register, gap=1, prepare=lambda p: reg.clean(p, "scan"))
    steps = []
    for i in range(3):
        pts = (world - [0.5 * i, 0, 0]).astype(np.float32)
        steps.append(odo.process(pts, NS + i * DT_NS, "velodyne"))
    assert isinstance(steps[1].info, RegistrationResult)
    np.testing.assert_allclose(steps[1].relative_lidar, steps[1].info.transform)
    np.testing.assert_allclose(steps[2].pose, steps[1].pose @ steps[2].relative, atol=1e-9)
    with pytest.raises(ScanRejected) as exc:
        odo.process(np.zeros((10, 3), np.float32), NS + 3 * DT_NS, "velodyne")
    assert exc.value.kind == "points"


# ------------------------------------------------------- verification rejects and re-anchoring

class Verified:
    """Ground truth with a verdict: pairs across places (or with a garbage scan) are rejected.

    ``place[i]`` names the place scan i was taken at; the pipeline "verifies" a pair when both
    scans are of the same place and neither is garbage. Accepted estimates carry a covariance.
    """

    def __init__(self, poses, place, garbage=(), cov=None):
        self.gt, self.place, self.garbage = GroundTruth(poses), place, set(garbage)
        self.cov = np.diag([1e-3] * 3 + [1e-5] * 3) if cov is None else cov

    def __call__(self, source, target):
        from regformer_ros.registration.pipeline import PairEstimate
        i, j = int(source[0, 0]), int(target[0, 0])
        T = self.gt(source, target)
        ok = self.place[i] == self.place[j] and not ({i, j} & self.garbage)
        return PairEstimate(T, ok, "" if ok else "structure inlier fraction 0.10 < 0.50",
                            self.cov if ok else None)

    @property
    def calls(self):
        return self.gt.calls


def test_a_jump_is_rejected_then_tracking_reanchors_at_the_new_place():
    P = trajectory(12)
    place = ["a"] * 6 + ["b"] * 6
    reg = Verified(P, place)
    odo = Odometry(reg, gap=1)
    steps = run(odo, range(12))
    assert all(s.accepted for s in steps[:6])
    s6, s7 = steps[6], steps[7]
    # the first scan of the new place: rejected, no relative pose, inflated covariance
    assert not s6.accepted and s6.relative is None and "inlier" in s6.reason
    assert np.trace(s6.pose_cov) >= 100 * np.trace(steps[5].pose_cov)
    # its pose is the constant-velocity prediction from scans 4 and 5
    inc = invert_transform(P[4]) @ P[5]
    np.testing.assert_allclose(s6.pose, P[5] @ inc, atol=1e-6)
    # scan 7 fails against scan 5 (old place), succeeds against scan 6: re-anchored there
    assert s7.accepted and s7.reanchored and s7.target_index == 6
    assert (7, 5) in reg.calls and (7, 6) in reg.calls
    np.testing.assert_allclose(s7.pose, s6.pose @ invert_transform(P[6]) @ P[7], atol=1e-6)
    # and tracking goes on at the new place, pair after pair
    for k in range(8, 12):
        assert steps[k].accepted and steps[k].target_index == k - 1 and not steps[k].reanchored
        np.testing.assert_allclose(steps[k].relative, invert_transform(P[k - 1]) @ P[k],
                                   atol=1e-9)
    assert odo.n_rejected == 1 and odo.n_reanchored == 1


def test_a_single_garbage_scan_is_skipped_without_reanchoring():
    P = trajectory(7)
    reg = Verified(P, ["a"] * 7, garbage={3})
    odo = Odometry(reg, gap=1)
    steps = run(odo, range(7))
    assert [s.accepted for s in steps] == [True, True, True, False, True, True, True]
    # scan 4 pairs with scan 2 (the last accepted), not with the garbage scan 3
    assert steps[4].target_index == 2 and not steps[4].reanchored
    np.testing.assert_allclose(steps[4].pose, P[4], atol=1e-9)
    np.testing.assert_allclose(steps[6].pose, P[6], atol=1e-9)
    assert odo.n_reanchored == 0


def test_rejects_at_gap_3_reanchor_and_restart_the_pairing_there():
    P = trajectory(12)
    place = ["a"] * 5 + ["b"] * 7
    odo = Odometry(Verified(P, place), gap=3)
    steps = run(odo, range(12))
    assert [s.accepted for s in steps[:5]] == [True] * 5
    assert not steps[5].accepted
    assert steps[6].reanchored and steps[6].target_index == 5
    # after the re-anchor the pair buffer restarts like a fresh start: 7 and 8 pair with 5
    assert [steps[k].job.target.index for k in (6, 7, 8, 9, 10)] == [5, 5, 5, 6, 7]
    # the rejected scan's own pair (the network lane may re-anchor it) is against scan 2
    assert steps[5].job.indices == (2, 5) and steps[5].job.prior_cov is None


def test_pose_covariance_accumulates_the_pair_covariances():
    P = trajectory(6)
    cov = np.diag([4e-4, 1e-4, 1e-4, 1e-6, 1e-6, 4e-6])
    odo = Odometry(Verified(P, ["a"] * 6, cov=cov), gap=1, relative_floor=[0.0] * 6)
    steps = run(odo, range(6))
    np.testing.assert_allclose(steps[0].pose_cov, 0.0)
    np.testing.assert_allclose(steps[1].pose_cov, cov, atol=1e-12)  # P_0 = I: the pair's own
    tr = [np.trace(s.pose_cov[:3, :3]) for s in steps]
    assert all(b > a for a, b in zip(tr[1:], tr[2:]))
    # the accumulated covariance matches a Monte Carlo of the perturbed composition
    from regformer_ros.geometry import perturb, pose_difference
    rng = np.random.default_rng(0)
    L = np.linalg.cholesky(cov)
    samples = []
    for _ in range(4000):
        X = np.eye(4)
        for k in range(1, 6):
            T = invert_transform(P[k - 1]) @ P[k]
            X = X @ perturb(T, L @ rng.normal(size=6))
        samples.append(pose_difference(X, P[5]))
    emp = np.cov(np.array(samples).T)
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(steps[5].pose_cov)),
                               rtol=0.08)


def test_refine_none_estimates_get_the_fallback_covariance_with_floors():
    P = trajectory(3)
    odo = Odometry(GroundTruth(P), gap=1, relative_fallback=[0.01] * 3 + [1e-4] * 3)
    steps = run(odo, range(3))
    np.testing.assert_allclose(np.diag(steps[1].relative_cov), [0.01] * 3 + [1e-4] * 3,
                               rtol=1e-6)
    with pytest.raises(ValueError, match="reject_inflation"):
        Odometry(GroundTruth(P), reject_inflation=10.0)


def test_an_outage_grows_the_covariance_with_time_and_never_moves_the_pose_back():
    """Rejected scans after verified ones: the pose is extrapolated up to max_prior_gap_s,
    then held (never back towards the last verified pose); the covariance is inflated once
    (consecutive rejects do not compound the factor 100) and then grows with the outage's
    length exactly as the model says; the twist is zeroed once the pose is held."""
    P = trajectory(30)
    place = ["a"] * 5 + ["garbage"] * 25     # never verifies again (each scan its own place)
    reg = Verified(P, {i: (p if p == "a" else f"g{i}") for i, p in enumerate(place)})
    odo = Odometry(reg, gap=1, max_prior_gap_s=1.0, outage_accel=(3.0, 1.0))
    steps = run(odo, range(30))
    rejected = [s for s in steps if not s.accepted]
    assert len(rejected) == 25 and odo.n_reanchored == 0
    tr = np.array([np.trace(s.pose_cov) for s in rejected])
    assert tr.min() >= 100 * np.trace(steps[4].pose_cov)
    assert np.isfinite(tr).all() and (np.diff(tr) > 0).all()
    # growth: (a t^2 / 2)^2 + (|v| (t - 1 s)+)^2 per translation axis, the same in rotation
    t = np.array([s.outage_s for s in rejected])
    np.testing.assert_allclose(t, (np.arange(25) + 1) * 0.1, atol=1e-9)
    xi = se3_log(invert_transform(P[3]) @ P[4]) / 0.1
    held = np.maximum(t - 1.0, 0.0)
    g = (3 * ((1.5 * t * t) ** 2 + (np.linalg.norm(xi[:3]) * held) ** 2)
         + 3 * ((0.5 * t * t) ** 2 + (np.linalg.norm(xi[3:]) * held) ** 2))
    np.testing.assert_allclose(tr - tr[0], g - g[0], rtol=1e-6, atol=1e-9)
    # the pose: extrapolated at constant velocity for 1 s, then held
    along = [float(np.linalg.norm(s.pose[:3, 3] - steps[4].pose[:3, 3])) for s in rejected]
    assert (np.diff(along) >= -1e-9).all()
    np.testing.assert_allclose(rejected[9].pose, rejected[-1].pose, atol=1e-9)
    np.testing.assert_allclose(rejected[9].pose, steps[4].pose @ se3_exp(xi * 1.0), atol=1e-6)
    assert np.linalg.norm(rejected[0].twist) > 0 and not rejected[-1].twist.any()
    assert np.diag(rejected[-1].twist_cov)[0] >= float(xi[:3] @ xi[:3])


def test_a_rejected_scan_inflates_the_last_covariances_once():
    """The first rejected scan's pose covariance is reject_inflation times (the last verified
    pose covariance + its step covariance), counted once each (issue 34: the pose covariance
    was added twice); below the horizon, with no outage growth, nothing else."""
    P = trajectory(10)
    place = ["a"] * 5 + ["garbage"] * 5
    reg = Verified(P, {i: (p if p == "a" else f"g{i}") for i, p in enumerate(place)})
    odo = Odometry(reg, gap=1, max_prior_gap_s=1.0, outage_accel=(0.0, 0.0),
                   reject_covariance=[1e-12] * 6)
    steps = run(odo, range(10))
    assert [s.accepted for s in steps] == [True] * 5 + [False] * 5
    want = odo.reject_inflation * (steps[4].pose_cov + steps[4].relative_cov)
    np.testing.assert_allclose(steps[5].pose_cov, want, rtol=1e-6, atol=1e-12)


def test_an_outage_covariance_only_grows_while_the_predicted_pose_turns():
    """A turning drive, a LiDAR mounted 1.5 m ahead of and 1.8 m above the base and yawed:
    over 20 rejected scans in the middle of the drive the published pose covariance never
    shrinks in any direction (each message's minus the one before is PSD), although the
    predicted pose turns by tens of degrees; it resets when tracking verifies again."""
    n = 40
    poses = [np.eye(4)]
    for _ in range(n - 1):        # 1 m and 3 deg of yaw per 0.1 s scan
        poses.append(poses[-1] @ se3_exp(np.array([1.0, 0.0, 0.0, 0.0, 0.0, 0.05])))
    P = np.stack(poses)
    E = make_transform(euler_to_matrix(0.02, -0.03, 0.6), [1.5, 0.1, 1.8])
    lost = set(range(10, 30))
    reg = Verified(P, {i: ("a" if i not in lost else f"g{i}") for i in range(n)},
                   cov=np.diag([2e-3, 1e-3, 5e-4, 1e-5, 2e-5, 4e-5]))
    odo = Odometry(reg, gap=1, extrinsic=E, max_prior_gap_s=3.0)
    steps = run(odo, range(n))
    rejected = [s for s in steps if not s.accepted]
    assert [s.index for s in rejected] == sorted(lost)
    yaw = math.degrees(se3_log(invert_transform(rejected[0].pose) @ rejected[-1].pose)[5])
    assert abs(yaw) > 40
    for a, b in zip(rejected, rejected[1:]):
        w = np.linalg.eigvalsh(b.pose_cov - a.pose_cov)
        assert w.min() >= -1e-9 * np.abs(w).max(), (b.index, w)
    after = steps[max(lost) + 2]
    assert after.accepted and np.trace(after.pose_cov) < np.trace(rejected[-1].pose_cov)


def test_rejects_before_any_velocity_is_known_cover_an_unknown_speed():
    """The first scans do not verify (an open place at the start of a drive): no velocity
    is known, so the pose stays at the first scan's while the vehicle moves on. Its
    covariance must cover any speed up to unknown_speed: (u t)^2 per translation axis,
    (w t)^2 per rotation axis, on top of the outage terms; the twist covariance u^2. The
    held pose's real error (a drive at about 10 m/s) stays within that sigma."""
    P = trajectory(12)           # about 1 m per 0.1 s scan along x
    place = ["a"] + ["garbage"] * 3 + ["b"] * 8
    reg = Verified(P, {i: (p if p != "garbage" else f"g{i}") for i, p in enumerate(place)})
    odo = Odometry(reg, gap=1, outage_accel=(3.0, 1.0), unknown_speed=(20.0, 1.0))
    steps = run(odo, range(12))
    assert [s.accepted for s in steps[:4]] == [True, False, False, False]
    for k in (1, 2, 3):
        t = 0.1 * k
        var_x = np.diag(steps[k].pose_cov)[0]
        assert var_x >= (20.0 * t) ** 2, (k, var_x)
        assert np.diag(steps[k].pose_cov)[5] >= (1.0 * t) ** 2
        assert np.diag(steps[k].twist_cov)[0] >= 20.0 ** 2
        err = np.linalg.norm(steps[k].pose[:3, 3] - (invert_transform(P[0]) @ P[k])[:3, 3])
        assert err ** 2 / var_x < 1.0, (k, err, var_x)
    with pytest.raises(ValueError, match="unknown_speed"):
        Odometry(reg, gap=1, unknown_speed=(-1.0, 1.0))


def test_motion_compensation_matches_the_exponential_and_undoes_a_rolling_shutter():
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.geometry import motion_compensate
    from regformer_ros.geometry import se3_exp
    rng = np.random.default_rng(0)
    p = rng.normal(size=(40, 3)) * 10
    t = rng.uniform(-0.1, 0.1, 40)
    xi = np.array([10.0, 0.5, 0.1, 0.02, -0.01, 0.5])
    want = np.stack([(se3_exp(xi * ti) @ np.r_[pi, 1.0])[:3] for pi, ti in zip(p, t)])
    np.testing.assert_allclose(motion_compensate(p, t, xi), want, atol=1e-5)
    # the simulator's rolling-shutter scan, deskewed with the true twist, is the static scan
    sim = Simulator(SimConfig(seed=5501, frames=4))
    raw, times = sim.scan_with_times(1)
    static = sim.scan(1)
    assert times.min() >= 0 and times.max() < 0.1
    assert np.abs(raw[:, :3] - static[:, :3]).max() > 0.2          # visibly distorted
    xi = se3_log(invert_transform(sim.poses_lidar[1]) @ sim.poses_lidar[2]) * 10.0
    np.testing.assert_allclose(motion_compensate(raw[:, :3], times, xi), static[:, :3],
                               atol=1e-4)
    # end-stamped (Velodyne): the sweep came from frame 0, times before the stamp
    raw, times = sim.scan_with_times(1, stamp="end")
    assert times.min() >= -0.1 and times.max() < 0
    xi = se3_log(invert_transform(sim.poses_lidar[0]) @ sim.poses_lidar[1]) * 10.0
    np.testing.assert_allclose(motion_compensate(raw[:, :3], times, xi), static[:, :3],
                               atol=1e-4)
    with pytest.raises(ValueError, match="stamp"):
        sim.scan_with_times(1, stamp="middle")


def test_deskew_on_rolling_shutter_scans_stays_stable_and_accurate():
    """The velocity -> deskew -> registration loop must not feed back (it did when scans
    were deskewed to the stamp instead of mid-sweep: errors doubled every few scans)."""
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.registration.pipeline import RegistrationPipeline

    sim = Simulator(SimConfig(seed=5502, frames=14, speed_min=9.0, speed_max=11.0,
                              speed_typical=10.0, stop_prob=0.0))
    pipe = RegistrationPipeline(None, seeds=("prior", "identity"), odometry="pairs")
    odo = Odometry(pipe, gap=1, deskew=True)
    errs = []
    for i in range(14):
        pts, times = sim.scan_with_times(i)
        scan = pipe.admit(pts, int(sim.times[i] * 1e9) + 1, "l", times=times)
        s = odo.process(scan, scan.stamp_ns, "l")
        assert s.accepted, s.reason
        if i:
            errs.append(np.linalg.norm(s.relative_lidar[:3, 3] - sim.pair_gt(i - 1, i)[:3, 3]))
        if i >= 3:
            assert scan.deskewed and scan.to_stamp is not None
    assert max(errs) < 0.02, errs
    assert max(errs[-4:]) < 0.02                     # no growth towards the end


@pytest.mark.parametrize("stamp", ["start", "end"])
def test_second_deskew_pass_with_the_scans_own_motion_beats_the_previous_velocity(stamp):
    """Deskewing with the previous velocity lags the sweep; the second pass (the scan's own
    tracked motion, then the map alignment again) must cut the rotation error of
    rolling-shutter scans, for start- and end-stamped sweeps, and stay stable. (Measured with
    the tracking lane: start 0.0171 -> 0.0082 deg, end 0.0144 -> 0.0101 deg mean; the
    stationary scans of the same drive give 0.0071.)"""
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.metrics import rre_deg
    from regformer_ros.registration.pipeline import RegistrationPipeline

    sim = Simulator(SimConfig(seed=5503, frames=16, speed_min=9.0, speed_max=11.0,
                              speed_typical=10.0, stop_prob=0.0))
    scans = [sim.scan_with_times(i, stamp=stamp) for i in range(16)]
    if stamp == "end":
        assert scans[3][1].max() <= 0 and scans[3][1].min() >= -0.1
    errs = {}
    for passes in (1, 2):
        pipe = RegistrationPipeline(None, seeds=("prior", "identity"))
        odo = Odometry(pipe, gap=1, deskew=True, deskew_passes=passes)
        e = []
        for i, (pts, times) in enumerate(scans):
            scan = pipe.admit(pts, int(sim.times[i] * 1e9) + 1, "l", times=times)
            s = odo.process(scan, scan.stamp_ns, "l")
            assert s.accepted, s.reason
            if i >= 4:
                e.append(rre_deg(s.relative_lidar, sim.pair_gt(i - 1, i)))
                assert (scan.raw_points is not None) and scan.deskewed
        errs[passes] = np.array(e)
    assert errs[2].mean() < 0.75 * errs[1].mean(), errs
    assert errs[2][-4:].max() < 0.1, errs                   # stable to the end


@pytest.mark.parametrize("kw, words", [(dict(deskew_passes=3), "deskew_passes"),
                                       (dict(chain_gate=0.0), "chain_gate"),
                                       (dict(gap=0), "gap")])
def test_odometry_options_are_validated(kw, words):
    with pytest.raises(ValueError, match=words):
        Odometry(lambda s, t: np.eye(4), **kw)


def test_the_extrinsic_is_set_before_the_first_scan_only():
    """The node sets the mount it found in TF before the first scan; afterwards the poses
    already published are in the old frame, so a change is refused."""
    from regformer_ros.registration.pipeline import RegistrationPipeline

    pipe = RegistrationPipeline(None, seeds=("identity",))
    odo = Odometry(pipe)
    E = make_transform(euler_to_matrix(0.0, 0.2, 0.0), [0.5, 0.0, 1.8])
    odo.set_extrinsic(E)
    np.testing.assert_allclose(odo.mount, E)
    np.testing.assert_allclose(pipe.mount_rotation, E[:3, :3])     # scans are levelled
    np.testing.assert_allclose(odo.extrinsic[:3, 3], E[:3, 3])
    np.testing.assert_allclose(odo.extrinsic[:3, :3], np.eye(3))
    with pytest.raises(ValueError, match="extrinsic"):
        odo.set_extrinsic(np.full((4, 4), np.nan))
    rng = np.random.default_rng(0)
    odo.process(rng.normal(size=(3000, 3)).astype(np.float32) * 10, 1, "lidar")
    with pytest.raises(ValueError, match="before the first scan"):
        odo.set_extrinsic(np.eye(4))


def test_odometry_covariances_against_exact_poses_on_a_simulated_drive():
    """NEES of the tracking lane against the simulator's exact poses (issue 34): per axis,
    the published pose covariance and each tracking step's covariance are not optimistic
    (mean e^2 / C at most NEES_MAX: 1 is consistent, and 40 samples of a consistent chi^2(1)
    average 1 +- 0.22), on a held-out town driven at 9-11 m/s."""
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.metrics import nees
    from regformer_ros.geometry import pose_difference
    from regformer_ros.registration.pipeline import RegistrationPipeline

    NEES_MAX = 3.0
    sim = Simulator(SimConfig(seed=6101, frames=41, speed_min=9.0, speed_max=11.0))
    pipe = RegistrationPipeline(None, seeds=("prior", "identity"))
    odo = Odometry(pipe, gap=1, heading="off")
    P0 = sim.poses_lidar[0]
    pose_e, pose_c, step_e, step_c = [], [], [], []
    for i in range(41):
        step = odo.process(sim.scan(i), 5 * NS + i * DT_NS, "lidar")
        if i == 0:
            continue
        assert step.accepted, (i, step.reason)
        gt = invert_transform(P0) @ sim.poses_lidar[i]
        pose_e.append(pose_difference(step.pose_lidar, gt))
        pose_c.append(step.pose_cov)
        step_e.append(pose_difference(step.relative_lidar,
                                      invert_transform(sim.poses_lidar[i - 1]) @ sim.poses_lidar[i]))
        step_c.append(step.relative_cov)
    n_pose, n_step = nees(pose_e, pose_c), nees(step_e, step_c)
    print("pose NEES", np.round(n_pose, 3), "step NEES", np.round(n_step, 3))
    assert (n_pose <= NEES_MAX).all(), n_pose
    assert (n_step <= NEES_MAX).all(), n_step
