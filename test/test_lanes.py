"""The two lanes: the tracking lane's gap pairs, the network lane's answers (published,
checked against the tracked chain, re-anchoring tracking, dropped after a reset), and the
network lane in its own process giving the same answers as in this one.
"""
import time

import numpy as np
import pytest

from regformer_ros.geometry import invert_transform, make_transform
from regformer_ros.odometry.lanes import NetworkLane
from regformer_ros.odometry.odometry import Odometry
from regformer_ros.registration.pipeline import PairEstimate, Scan

from test_odometry import DT_NS, NS, scan, trajectory

COV = np.diag([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6])


class TwoLanes:
    """A pipeline whose tracking fails on the ``lost`` scans (as the map alignment diverges
    from a bad prediction) while the network lane registers any pair (ground truth, or the
    ground truth moved by ``offset`` (4, 4))."""

    mode = "gicp"

    def __init__(self, poses, lost=(), offset=None):
        self.poses, self.lost, self.offset = poses, set(lost), offset
        self.tracked, self.registered = [], []

    def _T(self, source, target):
        i, j = int(source.points[0, 0]), int(target.points[0, 0])
        return i, j, invert_transform(self.poses[j]) @ self.poses[i]

    def admit(self, points, stamp_ns=0, frame_id="", times=None):
        return Scan(np.asarray(points, dtype=np.float32), int(stamp_ns), str(frame_id))

    def track(self, source, target, prior=None):
        i, j, T = self._T(source, target)
        self.tracked.append((i, j))
        ok = i not in self.lost
        return PairEstimate(T, ok, "" if ok else "the map alignment diverged",
                            COV if ok else None)

    def register(self, source, target, prior=None):
        i, j, T = self._T(source, target)
        self.registered.append((i, j))
        if self.offset is not None:
            T = T @ self.offset
        return PairEstimate(T, True, "", COV, levels=np.stack([T] * 4), seed="net0")


def feed(odo, lane, idx, deterministic=True, late=()):
    """Scans ``idx`` through the tracking lane; each job's answer applied at once (or, for
    the sources in ``late``, after the next scan) -> (steps, pair steps)."""
    steps, pairs, waiting = [], [], []
    for i in idx:
        s = odo.process(scan(i), 5 * NS + i * DT_NS, "l")
        steps.append(s)
        for job in waiting:
            pairs.append(odo.apply(job, lane.register(job)))
        waiting = []
        if s.job is None:
            continue
        if s.job.source.index in late:
            waiting.append(s.job)
        else:
            pairs.append(odo.apply(s.job, lane.register(s.job)))
    return steps, pairs


def test_a_network_pair_re_anchors_tracking_that_lost_the_scan():
    """Tracking loses scan 1 (large motion from no velocity: the start of a drive); the
    network lane's verified pair (0, 1) gives scan 1 its pose and tracking resumes from it."""
    P = trajectory(6)
    pipe = TwoLanes(P, lost={1})
    odo = Odometry(pipe, gap=1)
    steps, pairs = feed(odo, NetworkLane(pipe), range(6))
    assert not steps[1].accepted and steps[1].job.indices == (0, 1)
    assert pairs[0].accepted and pairs[0].reanchored
    assert odo.n_pairs_reanchored == 1 and odo.n_reanchored == 0
    # scan 2 is tracked from the re-anchored scan 1, at the right pose
    assert steps[2].accepted and steps[2].target_index == 1
    for k in range(2, 6):
        np.testing.assert_allclose(steps[k].pose, P[k], atol=1e-9)
    assert (2, 1) in pipe.tracked


def test_a_late_network_pair_re_anchors_after_more_lost_scans():
    """Real-time: the answer for (0, 1) comes back after scans 2 and 3 were lost too; it
    re-anchors tracking at scan 1, and scan 4 is tracked from there (a prediction over three
    scans), at the right pose. A pair whose source tracking had verified re-anchors nothing."""
    P = trajectory(7)
    pipe = TwoLanes(P, lost={1, 2, 3})
    odo = Odometry(pipe, gap=1)
    steps, pairs = feed(odo, NetworkLane(pipe), [0, 1], late={1})
    steps += [odo.process(scan(i), 5 * NS + i * DT_NS, "l") for i in (2, 3)]
    jobs = [s.job for s in steps]
    assert [s.accepted for s in steps] == [True, False, False, False]
    p1 = odo.apply(jobs[1], NetworkLane(pipe).register(jobs[1]))
    assert p1.accepted and p1.reanchored
    s4 = odo.process(scan(4), 5 * NS + 4 * DT_NS, "l")
    assert s4.accepted and s4.target_index == 1
    np.testing.assert_allclose(s4.pose, P[4], atol=1e-9)
    # the lost scans 2 and 3 had their own pairs (against scan 0): their answers now come
    # after tracking moved on from scan 1 past them, and re-anchor nothing
    for job in jobs[2:]:
        p = odo.apply(job, NetworkLane(pipe).register(job))
        assert p.accepted and not p.reanchored
    assert odo.n_pairs_reanchored == 1


def test_a_verified_pair_that_disagrees_with_the_tracked_chain_is_counted_or_refused():
    """The lane's answer 1 m off the tracked chain: counted as inconsistent and not published
    (the default gate, issue 35); with ``chain_gate=None``, counted and published. The first
    pair (0, 1) spans one tracking step, tracking's own registration of the same two scans:
    not checked (no scan between them)."""
    from regformer_ros.odometry.odometry import CHAIN_GATE

    def split(pairs):
        one = [p for p in pairs if p.source_index - p.target_index < 2]
        return one, [p for p in pairs if p.source_index - p.target_index >= 2]

    P = trajectory(5)
    off = make_transform(np.eye(3), [1.0, 0.0, 0.0])     # the lane's answer 1 m off
    pipe = TwoLanes(P, offset=off)
    odo = Odometry(pipe, gap=2, chain_gate=None)
    _, pairs = feed(odo, NetworkLane(pipe), range(5))
    one, pairs = split(pairs)
    assert one and all(p.accepted and np.isnan(p.chain_distance) for p in one)
    assert pairs and all(p.accepted and p.chain_distance > CHAIN_GATE for p in pairs)
    assert odo.n_pairs_inconsistent == len(pairs) == odo.n_pairs_accepted - len(one)
    odo = Odometry(pipe, gap=2)
    assert odo.chain_gate == CHAIN_GATE
    steps, pairs = feed(odo, NetworkLane(pipe), range(5))
    one, pairs = split(pairs)
    assert all(s.accepted for s in steps)
    assert pairs and not any(p.accepted for p in pairs)
    assert all("disagrees with the tracked chain" in p.reason for p in pairs)
    assert all(p.chain_distance > odo.chain_gate for p in pairs)
    assert odo.n_pairs_inconsistent == len(pairs) and odo.n_pairs_accepted == len(one)
    # the same answers without the offset agree (distance ~0) and are published
    pipe2 = TwoLanes(P)
    odo2 = Odometry(pipe2, gap=2, chain_gate=CHAIN_GATE)
    _, pairs2 = feed(odo2, NetworkLane(pipe2), range(5))
    one, pairs2 = split(pairs2)
    assert pairs2 and all(p.accepted and p.chain_distance < 1e-6 for p in pairs2)
    assert odo2.n_pairs_inconsistent == 0


HESSIAN = COV / 100


class RefusedLane(TwoLanes):
    """The network lane's GICP refuses every pair as ``kind`` (as on a straight road seen
    sparsely), its estimate ``offset`` from the truth, weakest direction ``weak`` (target
    frame), with a Hessian covariance HESSIAN far tighter than the chain's (what a degenerate
    GICP claims along its weak direction)."""

    def __init__(self, poses, kind, offset, weak=(1.0, 0.0, 0.0), lost=()):
        super().__init__(poses, lost=lost, offset=offset)
        self.kind, self.weak = kind, np.asarray(weak, dtype=float)

    def register(self, source, target, prior=None):
        i, j, T = self._T(source, target)
        # the offset in the target frame, where the weak direction is given
        return PairEstimate(self.offset @ T, False, f"refused ({self.kind})", None,
                            levels=np.stack([T] * 4), seed="net0", kind=self.kind,
                            refused_covariance=HESSIAN, weak_axis=self.weak)


def test_a_pair_the_scans_cannot_settle_is_fused_with_the_chain_along_its_weak_axis():
    """Issue 35: a pair refused as degenerate (or with little overlap), 0.5 m long along its
    weak direction: with a verified chain it is published fused, the weak direction taken
    from the chain (so the 0.5 m is gone) and a covariance there near the chain's, not the
    Hessian's. Off along a constrained direction, or refused for free space, or with no
    verified chain, it is not published."""
    from regformer_ros.geometry import pose_difference

    P = trajectory(6)
    along = make_transform(np.eye(3), [0.5, 0.0, 0.0])
    for kind in ("degenerate", "overlap", "ambiguous"):
        pipe = RefusedLane(P, kind, along)
        odo = Odometry(pipe, gap=2, relative_floor=[1e-10] * 6)   # the Hessian's own
        _, pairs = feed(odo, NetworkLane(pipe), range(6))
        assert not pairs[0].accepted          # (0, 1): one step, no chain to settle it
        pairs = pairs[1:]
        assert pairs and all(p.accepted and p.from_chain == kind for p in pairs), kind
        assert odo.n_pairs_from_chain == len(pairs) == odo.n_pairs_accepted
        for p in pairs:
            truth = invert_transform(P[p.target_index]) @ P[p.source_index]
            err = pose_difference(p.relative_lidar, truth)
            assert np.abs(err[:3]).max() < 0.01, err        # the 0.5 m came from the chain
            # along x the chain's sigma (two tracking steps of COV, or CHAIN_DRIFT of its
            # length), not the Hessian's; across it the pair's own (fused: a little tighter)
            sx, sy = np.sqrt(np.diag(p.relative_cov)[:2])
            assert 0.7 * np.sqrt(2 * COV[0, 0]) < sx < 0.1, sx
            assert sy <= np.sqrt(HESSIAN[1, 1]) * 1.001 and sx > 5 * sy, (sx, sy)
    # the 0.5 m across the weak direction: the chain disagrees, nothing is published
    pipe = RefusedLane(P, "degenerate", along, weak=(0.0, 1.0, 0.0))
    odo = Odometry(pipe, gap=2)
    _, pairs = feed(odo, NetworkLane(pipe), range(6))
    assert pairs and not any(p.accepted for p in pairs)
    assert all("does not settle it" in p.reason and p.chain_distance > odo.chain_gate
               for p in pairs[1:])
    # refused for free space (the pose is wrong): never rescued, even right on the chain
    pipe = RefusedLane(P, "free_space", np.eye(4))
    odo = Odometry(pipe, gap=2)
    _, pairs = feed(odo, NetworkLane(pipe), range(6))
    assert pairs and not any(p.accepted for p in pairs) and odo.n_pairs_from_chain == 0
    # no verified chain (tracking lost the sources): refused as before
    pipe = RefusedLane(P, "degenerate", np.eye(4), lost=(2, 3, 4, 5))
    odo = Odometry(pipe, gap=2)
    _, pairs = feed(odo, NetworkLane(pipe), range(6))
    assert pairs and not any(p.accepted for p in pairs if p.source_index >= 2)


def test_answers_to_pairs_from_before_a_reset_are_dropped():
    P = trajectory(4)
    pipe = TwoLanes(P)
    odo = Odometry(pipe, gap=1)
    odo.process(scan(0), NS, "l")
    job = odo.process(scan(1), NS + DT_NS, "l").job
    odo.reset()
    assert odo.apply(job, NetworkLane(pipe).register(job)) is None
    assert odo.n_pairs == 0


def test_the_inbox_hands_answers_before_scans_and_keeps_the_newest_scan():
    from regformer_ros.odometry.slot import Inbox

    box = Inbox(1)
    assert box.get_any(timeout=0.01) is None
    assert box.put("scan 1") is None and box.put("scan 2") == "scan 1"   # latest wins
    box.put_answer("pair a")
    box.put_answer("pair b")                                             # never dropped
    assert [box.get_any(0.01) for _ in range(4)] == [
        ("answer", "pair a"), ("answer", "pair b"), ("scan", "scan 2"), None]
    box.put("scan 3")
    box.put_answer("pair c")
    assert box.clear() == 1 and box.get_any(timeout=0.01) is None        # a reset
    box.close()
    box.put_answer("late")                                               # ignored once closed
    assert box.get_any(timeout=0.01) is None


def test_a_lane_that_cannot_register_answers_a_rejected_pair():
    P = trajectory(3)
    pipe = TwoLanes(P)
    odo = Odometry(pipe, gap=1)
    odo.process(scan(0), NS, "l")
    job = odo.process(scan(1), NS + DT_NS, "l").job

    def boom(*a, **k):
        raise ValueError("source: 12 usable points, fewer than min_points=100")

    pipe.register = boom
    est = NetworkLane(pipe).register(job)
    assert not est.accepted and "min_points" in est.reason
    p = odo.apply(job, est)
    assert not p.accepted and p.relative is None


# ----------------------------------------------------------------- the lane's own process

@pytest.fixture(scope="module")
def small_weights(tmp_path_factory):
    import torch
    from regformer_ros.model.regformer import RegFormer, RegFormerConfig
    from regformer_ros.protocol import sensor_preset
    from regformer_ros.registration.registrar import save_weights

    torch.manual_seed(0)
    path = tmp_path_factory.mktemp("lane") / "untrained_16x256.pt"
    save_weights(path, RegFormer(RegFormerConfig(sensor=sensor_preset("vlp16", width=256))),
                 meta={"trained": False, "note": "test weights"})
    return path


def test_the_lane_process_answers_as_the_lane_in_this_process_and_latest_wins(small_weights):
    """One code path: the network lane in its own process gives bit-for-bit the estimate the
    lane gives here, on the same pair (the scans cross once, with the tracking lane's
    downsampled cloud); a job offered while one waits replaces it; a dead pipe is reported."""
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.odometry.lane_process import LaneProcess, LaneSpec
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.registrar import Registrar

    sim = Simulator(SimConfig(seed=9191, frames=6))
    tracking = RegistrationPipeline(None, seeds=("prior", "identity"))
    odo = Odometry(tracking, gap=2)
    jobs = []
    for i in range(6):
        s = odo.process(sim.scan(i), int(sim.times[i] * 1e9) + 1, "l")
        assert s.accepted, s.reason
        jobs.append(s.job)
    answers = []
    lane = LaneProcess(LaneSpec(weights=str(small_weights), torch_threads=1, nice=0,
                                backend="eager"),
                       on_result=lambda job, est, ms: answers.append((job, est, ms)))
    try:
        info = lane.wait_ready(120)
        assert info["trained"] is False and info["backend"] == "eager"
        lane.offer(jobs[2])
        deadline = time.monotonic() + 60
        while not answers and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(answers) == 1 and answers[0][0] is jobs[2]
        # latest wins: while the lane works on 5, jobs 3 and 4 wait in turn; 3 is dropped
        lane.offer(jobs[5])
        while not lane.busy and time.monotonic() < deadline:
            time.sleep(0.001)
        assert lane.offer(jobs[3]) is None
        assert lane.offer(jobs[4]) is jobs[3]
        while len(answers) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        time.sleep(0.5)
        assert [a[0].source.index for a in answers] == [2, 5, 4] and lane.dropped == 1
    finally:
        lane.close()
    assert not lane.alive
    reg = Registrar.load(str(small_weights), backend="eager")
    inline = NetworkLane(RegistrationPipeline(reg))
    for job, est, _ in answers:
        mine = inline.register(job)
        assert mine.accepted == est.accepted and mine.reason == est.reason
        np.testing.assert_allclose(est.levels, mine.levels, atol=1e-6)
        np.testing.assert_allclose(est.transform, mine.transform, atol=1e-9)


def test_a_lane_process_that_cannot_load_the_weights_says_why(tmp_path):
    from regformer_ros.odometry.lane_process import LaneError, LaneProcess, LaneSpec

    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"not a weight file")
    lane = LaneProcess(LaneSpec(weights=str(bad), nice=0), on_result=lambda *a: None,
                       on_log=lambda level, line: None)
    try:
        with pytest.raises(LaneError, match="failed to start"):
            lane.wait_ready(120)
        assert not lane.alive
    finally:
        lane.close()
