"""The driving direction (odometry.heading): the estimator, the registrar's turned input,
the training data turned alike, and the odometry and eval measuring it on a turned LiDAR."""
import math

import numpy as np
import pytest

from conftest import simulate_root
from regformer_ros.data.dataset import PairDataset
from regformer_ros.data.kitti import KittiSequence, turn_sequence
from regformer_ros.geometry import yaw_transform
from regformer_ros.odometry.heading import (HeadingConfig, HeadingEstimator, heading_from_poses,
                                            parse_heading)


def _step(deg, dist=0.5):
    T = np.eye(4)
    T[:2, 3] = dist * np.cos(np.radians(deg)), dist * np.sin(np.radians(deg))
    return T


def test_estimator_decides_after_its_travel_and_keeps_it():
    est = HeadingEstimator(HeadingConfig(min_travel_m=2.0))
    got = [est.add(_step(124.0)) for _ in range(6)]
    assert got[:3] == [None, None, None]            # 1.5 m: not yet
    assert got[3] == pytest.approx(124.0)            # 2.0 m
    assert got[4:] == [None, None]                   # decided once
    assert est.heading_deg == pytest.approx(124.0)
    assert "124" in est.describe()


def test_estimator_deadband_gap_and_standing_still():
    est = HeadingEstimator()
    for _ in range(100):
        assert est.add(_step(0.0, 0.001)) is None    # jitter below min_step_m
    assert est.travel_m == 0.0
    # a gap-5 pair moved 2.5 m over 5 frames: 0.5 m of travel
    assert est.add(_step(10.0, 2.5), gap=5) is None and est.travel_m == pytest.approx(0.5)
    for _ in range(3):
        h = est.add(_step(10.0))
    assert h == 0.0 and est.measured_deg == pytest.approx(10.0)    # within 20 deg: untouched


def test_estimator_waits_on_back_and_forth():
    est = HeadingEstimator()
    for k in range(40):
        assert est.add(_step(90.0 if k % 2 else -90.0)) is None
    assert est.heading_deg is None and est.consistency < 0.1


def test_heading_from_poses_of_a_turning_drive():
    # a car driving along its own x through a gentle curve (radius 29 m): the direction stays
    # +x (then turned by 90)
    P, poses = np.eye(4), []
    for _ in range(20):
        poses.append(P.copy())
        step = _step(0.0, 0.5)
        step[:3, :3] = yaw_transform(1.0)[:3, :3]
        P = P @ step
    M = yaw_transform(90.0)
    assert heading_from_poses(np.stack(poses)).heading_deg == 0.0
    turned = heading_from_poses(M @ np.stack(poses) @ M.T)
    assert turned.heading_deg == pytest.approx(90.0, abs=1e-6)


def test_a_reversing_start_is_revised_once_the_robot_drives_forward():
    """Issue 34: a drive that backs up 2.5 m first decides -180 deg; driving forward, the
    direction of all the straight motion turns round and the heading follows (once, with a
    note), then stays."""
    est = HeadingEstimator(HeadingConfig(min_travel_m=2.0))
    got = [est.add(_step(180.0)) for _ in range(5)]
    assert got[3] == pytest.approx(180.0) and est.n_revisions == 0
    got = [est.add(_step(0.0)) for _ in range(30)]
    changes = [(k, h) for k, h in enumerate(got) if h is not None]
    assert changes == [(8, 0.0)], changes          # 4.5 m forward: 2 m net ahead
    assert est.heading_deg == 0.0 and est.n_revisions == 1
    assert "revised" in est.describe()


def test_turning_in_place_with_a_lever_arm_is_not_a_driving_direction():
    """A LiDAR 0.3 m ahead of the axle of a robot that turns in place moves sideways (about
    +95 deg in its frame); those steps turn far more than max_turn_per_m and do not count.
    The forward drive after them decides +x."""
    L = np.eye(4)
    L[0, 3] = 0.3
    turn = np.linalg.inv(L) @ yaw_transform(10.0) @ L        # the LiDAR's motion in its frame
    assert math.degrees(math.atan2(turn[1, 3], turn[0, 3])) == pytest.approx(95.0)
    est = HeadingEstimator()
    for _ in range(72):                                       # two full turns
        assert est.add(turn) is None
    assert est.heading_deg is None and est.turning_m == pytest.approx(72 * 0.0523, rel=1e-2)
    hs = [est.add(_step(3.0)) for _ in range(6)]
    assert hs[3] == 0.0 and est.measured_deg == pytest.approx(3.0)


def _odometry_drive(direction_deg, n, extrinsic=None, heading="auto"):
    from regformer_ros.odometry.odometry import Odometry
    from test_lanes import TwoLanes
    from test_odometry import scan
    P = np.stack([np.eye(4)] * n)
    P[:, 0, 3] = 0.5 * np.arange(n) * math.cos(math.radians(direction_deg))
    P[:, 1, 3] = 0.5 * np.arange(n) * math.sin(math.radians(direction_deg))
    odo = Odometry(TwoLanes(P), gap=1, extrinsic=extrinsic, heading=heading)
    feed = lambda: [odo.process(scan(i), (5 + i) * 10**8 + 10**9, "l") for i in range(n)]  # noqa: E731
    return odo, feed


def test_odometry_heading_reset_known_mount_and_numbers():
    odo, feed = _odometry_drive(124.0, 8)
    notes = [s.heading_note for s in feed() if s.heading_note]
    assert len(notes) == 1 and "+124.0 deg" in notes[0]
    assert odo.heading_deg == pytest.approx(124.0)
    odo.reset()                          # a reset measures again
    assert odo.heading_deg == 0.0 and odo.heading_estimator.heading_deg is None
    feed()
    assert odo.heading_deg == pytest.approx(124.0)
    # a known mount: the scans are turned by it, the base drives along +x: 0, nothing measured
    odo, feed = _odometry_drive(124.0, 8, extrinsic=yaw_transform(-124.0))
    assert not any(s.heading_note for s in feed())
    assert odo.heading_estimator is None and odo.heading_deg == 0.0 and odo.mount_known
    assert "mount is known" in odo.describe_heading()
    # a number is kept through a reset; off is 0
    odo, feed = _odometry_drive(124.0, 8, heading=124)
    feed()
    odo.reset()
    assert odo.heading_deg == 124.0 and "given" in odo.describe_heading()
    odo, feed = _odometry_drive(124.0, 8, heading="off")
    feed()
    assert odo.heading_deg == 0.0


def test_parse_heading():
    assert parse_heading("auto") == "auto" and parse_heading(" OFF ") == "off"
    assert parse_heading("-124.5") == -124.5 and parse_heading(90) == 90.0
    assert parse_heading(None) == "off"
    for bad in ("left", "nan", float("inf")):
        with pytest.raises(ValueError, match="heading"):
            parse_heading(bad)


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    """A simulated drive along +x, and the same drive seen by a LiDAR turned by -110 deg."""
    root = simulate_root(tmp_path_factory, "heading_sim", "00", 24, 9301)
    turned = tmp_path_factory.mktemp("heading_turned")
    turn_sequence(root, "00", 110.0, turned, "00")
    return root, turned


def test_turn_sequence(sim):
    root, turned = sim
    a, b = KittiSequence(root, "00"), KittiSequence(turned, "00")
    M = yaw_transform(110.0)
    assert np.allclose(b.scan(3)[:, :3], a.scan(3)[:, :3] @ M[:3, :3].T, atol=1e-4)
    assert np.allclose(b.pair_gt(2, 7), M @ a.pair_gt(2, 7) @ M.T, atol=1e-6)


def test_registrar_heading_is_the_same_network_on_turned_scans(sim):
    from regformer_ros.registration.registrar import Registrar

    root, turned = sim
    a, b = KittiSequence(root, "00"), KittiSequence(turned, "00")
    reg = Registrar.load(None, seed=0, backend="eager")
    T0 = reg.register(a.scan(5), a.scan(0)).transform
    reg.set_heading(110.0)
    T1 = reg.register(b.scan(5), b.scan(0)).transform
    M = yaw_transform(110.0)
    assert np.allclose(T1, M @ T0 @ M.T, atol=2e-3)
    lv, _ = reg.register_batch([b.scan(5)], [b.scan(0)])
    assert np.allclose(lv[0, -1], T1, atol=2e-3)
    reg.set_heading(470.0)                      # wraps to 110: nothing changes
    assert reg.heading_deg == pytest.approx(110.0)
    with pytest.raises(ValueError, match="finite"):
        reg.set_heading(float("nan"))


def test_pipeline_encodes_again_after_the_heading_changes(sim):
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.registrar import Registrar

    root, _ = sim
    seq = KittiSequence(root, "00")
    reg = Registrar.load(None, seed=0, backend="eager")
    pipe = RegistrationPipeline(reg, refine="none")
    s, t = pipe.admit(seq.scan(4)), pipe.admit(seq.scan(0))
    first = pipe.register(s, t).transform
    reg.set_heading(90.0)
    turned = pipe.register(s, t).transform         # stale encodings would give `first` back
    assert s.encoded_heading == 90.0
    assert not np.allclose(first, turned, atol=1e-6)


def test_dataset_turns_a_turned_sequence_back(sim):
    root, turned = sim
    a = PairDataset(root, ["00"], gaps=[3], augmentation=None, heading="auto")
    b = PairDataset(turned, ["00"], gaps=[3], augmentation=None, heading="auto")
    off = PairDataset(turned, ["00"], gaps=[3], augmentation=None, heading="off")
    assert a.headings == {"00": 0.0} and off.headings == {"00": 0.0}
    assert b.headings["00"] == pytest.approx(110.0, abs=3.0)
    x, y, z = a.sample(4), b.sample(4), off.sample(4)
    err = math.radians(b.headings["00"] - 110.0)   # the measured direction's own error
    assert np.allclose(y["T"][:3, 3], x["T"][:3, 3], atol=0.02 + abs(err) * 2.0)
    assert not np.allclose(z["T"][:3, 3], x["T"][:3, 3], atol=0.3)
    assert b.describe()["headings_deg"] == {"00": b.headings["00"]}


def test_odometry_measures_the_turned_lidar_and_turns_the_network(sim):
    from regformer_ros.odometry.odometry import Odometry
    from regformer_ros.odometry.runner import kitti_frames, run_odometry
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.registrar import Registrar

    from regformer_ros.odometry.lanes import NetworkLane

    _, turned = sim
    seq = KittiSequence(turned, "00")
    reg = Registrar.load(None, seed=0, backend="eager")
    pipe = RegistrationPipeline(reg)
    odo, lane = Odometry(pipe, gap=1), NetworkLane(pipe)
    notes, jobs = [], []
    for _, stamp, fid, pts in kitti_frames(seq, 0, 12):
        step = odo.process(pts, stamp, fid)
        notes += [step.heading_note] if step.heading_note else []
        jobs += [step.job] if step.job is not None else []
    assert len(notes) == 1 and "turned by" in notes[0]
    assert odo.heading_deg == pytest.approx(110.0, abs=3.0)
    # the tracking lane decided it; the network lane turns the network by it per pair
    assert jobs[0].heading_deg == 0.0 and jobs[-1].heading_deg == odo.heading_deg
    assert reg.heading_deg == 0.0
    lane.register(jobs[-1])
    assert reg.heading_deg == pytest.approx(110.0, abs=3.0)
    # a number sets it, off clears it; refine none measures nothing
    assert Odometry(RegistrationPipeline(reg), heading=-30).heading_deg == -30.0
    assert Odometry(RegistrationPipeline(reg), heading="off").heading_deg == 0.0
    odo = Odometry(RegistrationPipeline(reg, refine="none"), gap=1)
    assert odo.heading_estimator is None
    run_odometry(odo, kitti_frames(seq, 0, 12), progress=False)
    assert odo.heading_deg == 0.0


def test_eval_heading_auto_on_a_turned_lidar(sim, capsys):
    """The shipped network alone on a LiDAR turned by -110 deg: off loses the pairs that the
    unturned drive registers; auto measures the direction and gets them back."""
    import json

    from regformer_ros.cli.main import main

    root, turned = sim
    rr = {}
    for name, r, h in (("plain", root, "off"), ("off", turned, "off"), ("auto", turned, "auto")):
        out = turned / f"eval_{name}"
        assert main(["eval", "--kitti", str(r), "--seqs", "00", "--gap", "5", "--refine",
                     "none", "--backend", "eager", "--heading", h, "--no-progress",
                     "--out", str(out)]) == 0
        rr[name] = json.loads((out / "eval.json").read_text())
    err = capsys.readouterr().err
    assert "driving direction" in err and "turned by" in err

    def recall(d):
        return d["overall"]["levels"]["0"]["rr"]

    assert rr["auto"]["sequences"]["00"]["heading_deg"] == pytest.approx(110.0, abs=3.0)
    assert recall(rr["plain"]) >= 0.5
    assert recall(rr["auto"]) >= recall(rr["plain"]) - 0.15
    assert recall(rr["off"]) <= recall(rr["plain"]) - 0.3


def test_run_network_alone_measures_the_heading_first(sim, capsys):
    from regformer_ros.cli.main import main

    _, turned = sim
    assert main(["run", "--kitti", str(turned), "--seq", "00", "--stop", "10", "--refine",
                 "none", "--backend", "eager", "--no-progress",
                 "--out", str(turned / "traj_none.txt")]) == 0
    err = capsys.readouterr().err
    assert "heading: driving direction +1" in err and "turned by" in err


def test_pipeline_encodes_again_after_the_sensor_geometry_changes(sim):
    """Issue 34: a sensor detected after the first scans were encoded (or changed) must not
    pair encodings of two projection geometries: a scan encoded before ``adapt_to`` is
    encoded again with the new geometry."""
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.registrar import Registrar
    from regformer_ros.sensors import sensor_from_options

    root, _ = sim
    seq = KittiSequence(root, "00")
    reg = Registrar.load(None, seed=0, backend="eager")
    pipe = RegistrationPipeline(reg, refine="none")
    s, t = pipe.admit(seq.scan(4)), pipe.admit(seq.scan(0))
    pipe.register(s, t)
    before = reg.sensor
    assert s.encoded_sensor == before
    reg.adapt_to(sensor_from_options("hdl32e"))
    assert reg.sensor != before
    fresh = pipe.register(pipe.admit(seq.scan(4)), pipe.admit(seq.scan(0))).transform
    again = pipe.register(s, t).transform          # stale encodings would mix geometries
    assert s.encoded_sensor == reg.sensor and t.encoded_sensor == reg.sensor
    np.testing.assert_allclose(again, fresh, atol=1e-6)
