"""rosbag2 writing / reading (rosbags) and ``regformer kitti2bag`` on a tiny KITTI sequence."""
from __future__ import annotations

import shutil
import warnings
from pathlib import Path

import numpy as np
import pytest

from regformer_ros.data import bag
from regformer_ros.data.bag import BagError, BagWarning
from regformer_ros.data import kitti
from regformer_ros.data.kitti import KittiSequence
from regformer_ros.geometry import euler_to_matrix, make_transform

N_FRAMES = 5


def _make_sequence(root: Path, seq: str = "00", n: int = N_FRAMES, poses: bool = True,
                   seed: int = 0) -> KittiSequence:
    rng = np.random.default_rng(seed)
    d = root / "sequences" / seq
    (d / "velodyne").mkdir(parents=True)
    for i in range(n):
        pts = np.concatenate([rng.normal(scale=20, size=(200 + 10 * i, 3)),
                              rng.uniform(0, 1, size=(200 + 10 * i, 1))], axis=1)
        kitti.write_scan(d / "velodyne" / f"{i:06d}.bin", pts.astype(np.float32))
    kitti.write_calib(d / "calib.txt", make_transform(euler_to_matrix(-1.57, 0.01, -1.57),
                                                      [0.0, -0.08, -0.27]))
    # KITTI-like stamps: start at 0.0, ~10 Hz, irregular, 6 decimals in scientific notation
    t = np.cumsum(np.r_[0.0, rng.uniform(0.099, 0.105, n - 1)])
    (d / "times.txt").write_text("".join(f"{v:e}\n" for v in t))
    if poses:
        P = [make_transform(euler_to_matrix(0.001 * i, 0.02 * i, -0.003 * i), [0.1 * i, 0.0, 1.1 * i])
             for i in range(n)]
        kitti.write_poses(root / "poses" / f"{seq}.txt", np.stack(P))
    return KittiSequence(root, seq)


@pytest.fixture(scope="module")
def seq(tmp_path_factory) -> KittiSequence:
    return _make_sequence(tmp_path_factory.mktemp("kitti"))


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def written(request, seq, tmp_path_factory):
    out = tmp_path_factory.mktemp(f"bag_{request.param}") / "bag"
    info = bag.write_kitti_bag(seq, out, storage=request.param, progress=False)
    return request.param, out, info


def _storage_file(bag_dir: Path) -> Path:
    files = [p for p in bag_dir.iterdir() if p.suffix in (".mcap", ".db3")]
    assert len(files) == 1, files
    return files[0]


# ------------------------------------------------------------------ round trip


def test_round_trip_points_poses_stamps(seq, written):
    storage, out, info = written
    assert info["frames"] == N_FRAMES and info["gt_messages"] == N_FRAMES
    assert _storage_file(out).suffix == (".mcap" if storage == "mcap" else ".db3")
    clouds = list(bag.iter_bag_clouds(out, "/points"))
    assert len(clouds) == N_FRAMES
    expected_stamps = np.round(seq.times * 1e9).astype(np.int64)
    for i, (stamp, frame_id, pts) in enumerate(clouds):
        ref = seq.scan(i)
        assert pts.dtype == np.float32 and pts.shape == ref.shape == (200 + 10 * i, 4)
        assert np.array_equal(pts, ref)  # exact float32 equality, intensity included
        assert frame_id == "velodyne"
        assert stamp == expected_stamps[i]
    stamps, poses = bag.read_bag_odometry(out, "/ground_truth")
    assert stamps.dtype == np.int64 and np.array_equal(stamps, expected_stamps)
    assert poses.shape == (N_FRAMES, 4, 4)
    np.testing.assert_allclose(poses, seq.poses_lidar, atol=1e-9, rtol=0)
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)


def test_stamps_strictly_increasing_and_from_times_txt(seq, written):
    _, out, info = written
    stamps = [s for s, _, _ in bag.iter_bag_clouds(out)]
    assert all(b > a for a, b in zip(stamps, stamps[1:]))
    assert stamps[0] == 0 and info["first_stamp_ns"] == 0
    times = np.loadtxt(seq.dir / "times.txt")
    assert stamps[-1] == int(round(times[-1] * 1e9)) == info["last_stamp_ns"]


def test_topic_listing_and_odometry_frames(written):
    _, out, _ = written
    topics = bag.bag_topics(out)
    assert topics == {"/points": ("sensor_msgs/msg/PointCloud2", N_FRAMES),
                      "/ground_truth": ("nav_msgs/msg/Odometry", N_FRAMES)}
    assert topics["/points"].msgtype == "sensor_msgs/msg/PointCloud2"
    odo = [m for m in bag.iter_bag_messages(out, ["/ground_truth"])]
    assert len(odo) == N_FRAMES
    for m in odo:
        assert m.topic == "/ground_truth" and m.msgtype == "nav_msgs/msg/Odometry"
        assert m.msg.header.frame_id == "odom" and m.msg.child_frame_id == "velodyne"
        s = m.msg.header.stamp
        assert s.sec * 1_000_000_000 + s.nanosec == m.stamp_ns  # log time == header stamp


def test_raw_messages_are_time_ordered_and_rclpy_readable(seq, written):
    """The raw CDR in the bag is what rclpy deserializes (a replay can publish it as is)."""
    _, out, _ = written
    msgs = list(bag.iter_bag_messages(out))
    assert len(msgs) == 2 * N_FRAMES
    assert [m.stamp_ns for m in msgs] == sorted(m.stamp_ns for m in msgs)
    raw_only = list(bag.iter_bag_messages(out, ["/points"], deserialize=False))
    assert all(m.msg is None and isinstance(m.rawdata, bytes) for m in raw_only)
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import PointCloud2
    from nav_msgs.msg import Odometry
    from regformer_ros.ros import pointcloud2 as pc2
    rmsg = deserialize_message(raw_only[2].rawdata, PointCloud2)
    assert rmsg.header.frame_id == "velodyne" and rmsg.width == 220
    assert [f.name for f in rmsg.fields] == ["x", "y", "z", "intensity"]
    assert np.array_equal(pc2.decode(rmsg, ("x", "y", "z", "intensity")), seq.scan(2))
    odo_raw = next(m for m in msgs if m.topic == "/ground_truth").rawdata
    o = deserialize_message(odo_raw, Odometry)
    assert o.header.frame_id == "odom" and o.child_frame_id == "velodyne"


def test_frame_range_and_options(seq, tmp_path):
    out = tmp_path / "part"
    info = bag.write_kitti_bag(seq, out, start=1, stop=4, storage="sqlite3", frame_id="lidar",
                               odom_frame="world", points_topic="/velodyne_points",
                               gt_topic="/gt", base_epoch_ns=1_700_000_000_000_000_000,
                               progress=False)
    assert info["frames"] == 3
    assert set(bag.bag_topics(out)) == {"/velodyne_points", "/gt"}
    clouds = list(bag.iter_bag_clouds(out, "/velodyne_points"))
    assert [c[1] for c in clouds] == ["lidar"] * 3
    for (stamp, _, pts), i in zip(clouds, range(1, 4)):
        assert np.array_equal(pts, seq.scan(i))
        assert stamp == 1_700_000_000_000_000_000 + int(round(seq.times[i] * 1e9))
    stamps, poses = bag.read_bag_odometry(out, "/gt")
    np.testing.assert_allclose(poses, seq.poses_lidar[1:4], atol=1e-9)  # not re-based
    odo = next(bag.iter_bag_messages(out, ["/gt"]))
    assert odo.msg.header.frame_id == "world" and odo.msg.child_frame_id == "lidar"
    with pytest.raises(ValueError, match="frame range"):
        bag.write_kitti_bag(seq, tmp_path / "bad", start=3, stop=2, progress=False)
    with pytest.raises(ValueError, match="frame range"):
        bag.write_kitti_bag(seq, tmp_path / "bad", stop=N_FRAMES + 1, progress=False)
    with pytest.raises(ValueError, match="storage"):
        bag.write_kitti_bag(seq, tmp_path / "bad", storage="rosbag1", progress=False)
    assert not (tmp_path / "bad").exists()


def test_no_ground_truth_topic(seq, tmp_path):
    out = tmp_path / "nogt"
    info = bag.write_kitti_bag(seq, out, gt_topic=None, progress=False)
    assert info["gt_messages"] == 0
    assert list(bag.bag_topics(out)) == ["/points"]
    root = tmp_path / "kitti_test_seq"
    s = _make_sequence(root, "11", n=2, poses=False)
    info = bag.write_kitti_bag(s, tmp_path / "nogt2", progress=False)
    assert info["gt_messages"] == 0 and info["gt_topic"] is None
    assert list(bag.bag_topics(tmp_path / "nogt2")) == ["/points"]


# ------------------------------------------------------------------ errors


def test_refuses_to_overwrite(seq, written):
    _, out, _ = written
    before = sorted((p.name, p.stat().st_size) for p in out.iterdir())
    with pytest.raises(BagError, match="exists"):
        bag.write_kitti_bag(seq, out, progress=False)
    assert sorted((p.name, p.stat().st_size) for p in out.iterdir()) == before


def test_missing_topic_lists_present(written):
    _, out, _ = written
    with pytest.raises(BagError) as ei:
        list(bag.iter_bag_clouds(out, "/velodyne_points"))
    msg = str(ei.value)
    assert "/velodyne_points" in msg and "/points" in msg and "/ground_truth" in msg
    with pytest.raises(BagError, match="/nope"):
        bag.read_bag_odometry(out, "/nope")
    with pytest.raises(BagError, match="expected sensor_msgs/msg/PointCloud2"):
        list(bag.iter_bag_clouds(out, "/ground_truth"))
    with pytest.raises(BagError, match="has type sensor_msgs/msg/PointCloud2"):
        bag.read_bag_odometry(out, "/points")


def test_missing_bag(tmp_path):
    with pytest.raises(BagError, match="not found"):
        bag.bag_topics(tmp_path / "nothing")
    (tmp_path / "empty_dir").mkdir()
    with pytest.raises(BagError, match="metadata.yaml"):
        list(bag.iter_bag_clouds(tmp_path / "empty_dir"))


@pytest.mark.parametrize("frac", [0.5, 0.0])
def test_truncated_bag_raises_bag_error(written, tmp_path, frac):
    storage, out, _ = written
    cut = tmp_path / "cut"
    shutil.copytree(out, cut)
    f = _storage_file(cut)
    data = f.read_bytes()
    f.write_bytes(data[: int(len(data) * frac)])
    with pytest.raises(BagError, match="cut"):
        list(bag.iter_bag_clouds(cut))
    with pytest.raises(BagError):
        bag.read_bag_odometry(cut, "/ground_truth")
    with pytest.raises(BagError):
        bag.bag_topics(cut)
    with pytest.raises(BagError):
        list(bag.iter_bag_messages(cut))


def test_non_increasing_times_refused(tmp_path):
    s = _make_sequence(tmp_path / "k", n=3)
    s.times = np.array([0.0, 0.1, 0.1])
    with pytest.raises(BagError, match="strictly increasing: frame 2"):
        bag.write_kitti_bag(s, tmp_path / "dup", progress=False)
    assert not (tmp_path / "dup").exists()


def test_failed_write_removes_partial_bag(tmp_path):
    s = _make_sequence(tmp_path / "k", n=3)
    s.scan_paths[2].write_bytes(b"\x00" * 7)  # not a whole number of float32 points
    with pytest.raises(kitti.KittiFormatError):
        bag.write_kitti_bag(s, tmp_path / "partial", progress=False)
    assert not (tmp_path / "partial").exists()


def _hand_written_bag(path: Path, raw_messages):
    from rosbags.rosbag2 import StoragePlugin, Writer
    ts = bag.jazzy_typestore()
    with Writer(path, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        c = w.add_connection("/points", bag.POINTCLOUD2, typestore=ts)
        for i, raw in enumerate(raw_messages):
            w.write(c, 1000 * (i + 1), raw)


def test_undecodable_cloud_is_warned_and_skipped(tmp_path):
    from regformer_ros.ros import pointcloud2 as pc2
    ts = bag.jazzy_typestore()
    rng = np.random.default_rng(7)
    good0 = rng.normal(size=(50, 4)).astype(np.float32)
    good3 = rng.normal(size=(60, 4)).astype(np.float32)
    short = pc2.encode(rng.normal(size=(10, 4)).astype(np.float32), "velodyne", 3000,
                       msg_cls=ts.types[bag.POINTCLOUD2], typestore=ts)
    short.width = 20  # claims 20 points, carries 10
    raws = [bag.cloud_to_cdr(good0, 1000, "velodyne"),
            b"\x00\x01\x00\x00garbage",                      # not a CDR PointCloud2
            bytes(ts.serialize_cdr(short, bag.POINTCLOUD2)),  # inconsistent layout
            bag.cloud_to_cdr(good3, 4000, "velodyne")]
    _hand_written_bag(tmp_path / "b", raws)
    with pytest.warns(BagWarning) as rec:
        clouds = list(bag.iter_bag_clouds(tmp_path / "b"))
    assert [c[0] for c in clouds] == [1000, 4000]
    assert np.array_equal(clouds[0][2], good0) and np.array_equal(clouds[1][2], good3)
    texts = [str(w.message) for w in rec]
    assert any("message 1" in t for t in texts) and any("message 2" in t for t in texts)
    with pytest.warns(BagWarning, match="message 1"):
        msgs = list(bag.iter_bag_messages(tmp_path / "b"))
    assert len(msgs) == 4 and msgs[1].msg is None and msgs[1].rawdata == raws[1]


def test_cloud_without_intensity(tmp_path):
    xyz = np.random.default_rng(8).normal(size=(30, 3)).astype(np.float32)
    _hand_written_bag(tmp_path / "b", [bag.cloud_to_cdr(xyz, 5, "os", fields=("x", "y", "z"))])
    with pytest.warns(BagWarning, match="intensity"):
        (_, _, p4), = bag.iter_bag_clouds(tmp_path / "b")
    assert p4.shape == (30, 4) and np.array_equal(p4[:, :3], xyz) and not p4[:, 3].any()
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        (_, _, p3), = bag.iter_bag_clouds(tmp_path / "b", intensity=False)
        (_, _, pa), = bag.iter_bag_clouds(tmp_path / "b", intensity="auto")
    assert p3.shape == (30, 3) and pa.shape == (30, 3)


# ------------------------------------------------------------------ CLI


def test_cli_help(capsys):
    from regformer_ros.cli.main import main
    with pytest.raises(SystemExit) as ei:
        main(["kitti2bag", "--help"])
    assert ei.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--storage", "--start", "--stop", "--frame-id", "--topic", "--gt-topic", "OUT_BAG"):
        assert opt in out


def test_cli_run_and_errors(seq, tmp_path, capsys):
    from regformer_ros.cli.main import main
    out = tmp_path / "cli_bag"
    rc = main(["kitti2bag", str(seq.root), "0", str(out), "--storage", "sqlite3", "--start", "2",
               "--frame-id", "lidar_top", "--topic", "/lidar", "--no-progress"])
    assert rc == 0
    assert "3 scans" in capsys.readouterr().out
    assert bag.bag_topics(out) == {"/lidar": ("sensor_msgs/msg/PointCloud2", 3),
                                   "/ground_truth": ("nav_msgs/msg/Odometry", 3)}
    (stamp, fid, pts), *_ = bag.iter_bag_clouds(out, "/lidar")
    assert fid == "lidar_top" and np.array_equal(pts, seq.scan(2))

    def one_line_error(argv):
        rc = main(argv)
        err = capsys.readouterr().err.strip()
        assert rc == 2 and err.startswith("regformer: error:") and "\n" not in err
        return err

    assert "sequence 07" in one_line_error(["kitti2bag", str(seq.root), "07", str(tmp_path / "x")])
    assert "exists" in one_line_error(["kitti2bag", str(seq.root), "00", str(out)])
    assert "frame range" in one_line_error(["kitti2bag", str(seq.root), "00",
                                            str(tmp_path / "y"), "--stop", "99"])
    assert "topic" in one_line_error(["kitti2bag", str(seq.root), "00", str(tmp_path / "z"),
                                      "--topic", "points"])
    assert not (tmp_path / "x").exists() and not (tmp_path / "y").exists()


def test_match_stamps_exact_only():
    idx, ok = bag.match_stamps(np.array([10, 20, 30]), np.array([20, 25, 30, 40, 5]))
    assert ok.tolist() == [True, False, True, False, False]
    assert idx[ok].tolist() == [1, 2]
    idx, ok = bag.match_stamps(np.array([], dtype=np.int64), np.array([1, 2]))
    assert not ok.any() and len(idx) == 2


def test_bag2kitti_round_trip_with_and_without_poses(seq, written, tmp_path, capsys):
    """kitti2bag -> bag2kitti gives back the scans, their spacing in time and the poses."""
    from regformer_ros.cli.main import main

    bag_dir = written[1]
    out = tmp_path / "back"
    assert main(["bag2kitti", str(bag_dir), str(out), "--seq", "3", "--no-progress"]) == 0
    assert f"{len(seq)} scans" in capsys.readouterr().out
    back = KittiSequence(out, "03")
    assert len(back) == len(seq) and back.has_ground_truth
    for i in (0, len(seq) - 1):
        np.testing.assert_array_equal(back.scan(i), seq.scan(i))
    np.testing.assert_allclose(back.times - back.times[0], seq.times - seq.times[0], atol=1e-6)
    np.testing.assert_allclose(back.pair_gt(0, len(seq) - 1), seq.pair_gt(0, len(seq) - 1),
                               atol=1e-6)
    # an unlabelled recording: no poses file, so training asks for --pseudo-labels
    assert main(["bag2kitti", str(bag_dir), str(out), "--seq", "4", "--no-poses",
                 "--no-progress"]) == 0
    assert not KittiSequence(out, "04").has_ground_truth
    assert "no poses" in capsys.readouterr().out
    rc = main(["bag2kitti", str(bag_dir), str(out), "--seq", "4", "--no-progress"])
    assert rc == 2 and "--overwrite" in capsys.readouterr().err
    rc = main(["bag2kitti", str(bag_dir), str(out), "--topic", "/nope", "--no-progress"])
    assert rc == 2 and "topic" in capsys.readouterr().err


def test_a_bag_is_an_input_of_eval_and_train_as_it_is(tmp_path, monkeypatch, capsys):
    """`regformer eval --kitti BAG` and `regformer train --root BAG`: the bag is converted once
    into the cache (scans, stamps and its ground-truth topic as poses) and used as sequence
    00; the conversion is reused while the bag is unchanged."""
    import json

    from regformer_ros.cli.main import main as regformer
    from regformer_ros.data.inputs import as_kitti, kind_of
    from regformer_ros.data.simulate import SimConfig, simulate_sequence
    from regformer_ros.protocol import sensor_preset

    monkeypatch.setenv("REGFORMER_CACHE", str(tmp_path / "cache"))
    sim = tmp_path / "sim"
    simulate_sequence(sim, "00", SimConfig(seed=8051, frames=4,
                                           sensor=sensor_preset("vlp16", width=512)))
    out = tmp_path / "bag"
    bag.write_kitti_bag(KittiSequence(sim, "00"), out, progress=False)
    assert kind_of(out) == "bag" and kind_of(sim) == "kitti" and kind_of(tmp_path) == ""
    root, seq = as_kitti(out, progress=False)
    converted = KittiSequence(root, seq)
    original = KittiSequence(sim, "00")
    assert len(converted) == 4
    np.testing.assert_allclose(converted.poses_lidar, original.poses_lidar, atol=1e-5)
    np.testing.assert_allclose(converted.scan(2)[:, :3], original.scan(2)[:, :3], atol=1e-6)
    assert as_kitti(out, progress=False) == (root, seq)               # reused
    assert regformer(["eval", "--kitti", str(out), "--gap", "1", "--refine", "none",
                      "--out", str(tmp_path / "eval"), "--no-progress"]) == 0
    res = json.loads((tmp_path / "eval" / "eval.json").read_text())
    assert res["overall"]["levels"]["0"]["pairs"] == 3
    assert "Velodyne VLP-16" in capsys.readouterr().err
    # train on it: the same conversion, sequence 00, no validation (one recording); the
    # sensor detected and the network image the trained size over its FOV
    assert regformer(["train", "--root", str(out), "--out", str(tmp_path / "run"),
                      "--sensor", "auto", "--gaps", "1", "--max-steps", "1", "--batch-size",
                      "1", "--workers", "0", "--quiet"]) == 0
    got = capsys.readouterr()
    assert "training on it without validation" in got.out
    assert "sensor detected from 3 scans: Velodyne VLP-16" in got.err
    from regformer_ros.registration.registrar import build_model, read_weights
    net = build_model(read_weights(tmp_path / "run" / "last.pt")).cfg.sensor
    assert (net.height, net.width, net.fov_up_deg, net.fov_down_deg) == (64, 1792, 15.0, -15.0)
    assert len(list((tmp_path / "cache" / "inputs").iterdir())) == 1
    with pytest.raises(ValueError, match="not a KITTI-layout root"):
        as_kitti(tmp_path / "nothing_here")
