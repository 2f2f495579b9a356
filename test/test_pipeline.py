"""End-to-end data side: simulate -> read -> kitti2bag -> read back; run and eval commands."""
import json

import numpy as np
import pytest
from conftest import simulate_root

from regformer_ros.cli.main import main
from regformer_ros.data import bag as bagio
from regformer_ros.data.kitti import (KittiSequence, cam_to_lidar_poses, lidar_to_cam_poses,
                                      read_poses, write_calib, write_poses, write_scan)
from regformer_ros.geometry import euler_to_matrix, make_transform
from regformer_ros.metrics import read_tum_traj

FRAMES = 6


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    return simulate_root(tmp_path_factory, "sim", "04", FRAMES, 11)


def test_simulate_read_bag_round_trip(sim_root, tmp_path):
    seq = KittiSequence(sim_root, "04")
    assert len(seq) == FRAMES and seq.has_ground_truth
    out = tmp_path / "seq04"
    assert main(["kitti2bag", str(sim_root), "04", str(out), "--no-progress"]) == 0
    clouds = list(bagio.iter_bag_clouds(out, "/points"))
    assert len(clouds) == FRAMES
    for i, (stamp, frame_id, pts) in enumerate(clouds):
        assert frame_id == "velodyne"
        assert stamp == int(round(seq.times[i] * 1e9))
        np.testing.assert_array_equal(pts, seq.scan(i))
    stamps, poses = bagio.read_bag_odometry(out, "/ground_truth")
    np.testing.assert_allclose(poses, seq.poses_lidar, atol=1e-9)
    assert [c[0] for c in clouds] == stamps.tolist()


def test_calib_round_trip_recovers_lidar_motion(tmp_path):
    """A known LiDAR-frame motion written as camera-frame poses comes back through Tr."""
    Tr = make_transform(euler_to_matrix(-np.pi / 2 + 0.01, 0.002, -np.pi / 2 - 0.003), [0.27, -0.08, -0.06])
    step = make_transform(euler_to_matrix(0.001, -0.002, 0.05), [1.2, 0.1, 0.01])
    P = [np.eye(4)]
    for _ in range(4):
        P.append(P[-1] @ step)
    P = np.stack(P)
    root = tmp_path / "k"
    d = root / "sequences" / "00" / "velodyne"
    d.mkdir(parents=True)
    for i in range(5):
        write_scan(d / f"{i:06d}.bin", np.random.default_rng(i).normal(size=(50, 4)).astype(np.float32))
    write_calib(root / "sequences" / "00" / "calib.txt", Tr)
    (root / "poses").mkdir()
    write_poses(root / "poses" / "00.txt", lidar_to_cam_poses(P, Tr))
    cam = read_poses(root / "poses" / "00.txt")
    assert not np.allclose(cam[1], step, atol=1e-3)  # camera frame really differs
    seq = KittiSequence(root, "00")
    np.testing.assert_allclose(seq.poses_lidar, P, atol=1e-7)
    np.testing.assert_allclose(seq.pair_gt(1, 3), step @ step, atol=1e-7)
    np.testing.assert_allclose(cam_to_lidar_poses(lidar_to_cam_poses(P, Tr), Tr), P, atol=1e-12)
    # a calib.txt holding only the Tr line is accepted
    (root / "sequences" / "00" / "calib.txt").write_text(
        "Tr: " + " ".join(f"{v:.12e}" for v in Tr[:3].ravel()) + "\n")
    np.testing.assert_allclose(KittiSequence(root, "00").poses_lidar, P, atol=1e-7)


def _evo_parse_kitti(path):
    """evo's KITTI parser, strictly: 12 floats a line, 3 x 4 row-major."""
    mat = np.loadtxt(path)
    assert mat.ndim == 2 and mat.shape[1] == 12
    return mat.reshape(-1, 3, 4)


def test_run_over_kitti_and_bag(sim_root, tmp_path, capsys):
    traj = tmp_path / "traj.txt"
    rc = main(["run", "--kitti", str(sim_root), "--seq", "04", "--gap", "1", "--weights", "untrained",
               "--out", str(traj), "--plot", str(tmp_path / "t.png"), "--no-progress"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "pairs: RR" in out and "ATE" in out
    est = _evo_parse_kitti(traj)
    assert est.shape == (FRAMES, 3, 4)
    np.testing.assert_allclose(est[0], np.eye(4)[:3], atol=1e-9)  # same start as poses/04.txt
    gt = _evo_parse_kitti(sim_root / "poses" / "04.txt")
    assert gt.shape == est.shape
    assert (tmp_path / "t.png").stat().st_size > 1000

    bag = tmp_path / "b"
    assert main(["kitti2bag", str(sim_root), "04", str(bag), "--no-progress", "--storage", "sqlite3"]) == 0
    tum = tmp_path / "traj_tum.txt"
    assert main(["run", "--bag", str(bag), "--gap", "2", "--weights", "untrained", "--out", str(tum),
                 "--no-progress"]) == 0
    stamps, poses = read_tum_traj(tum)
    seq = KittiSequence(sim_root, "04")
    np.testing.assert_allclose(stamps, seq.times, atol=1e-6)
    # the bag run and the KITTI run use the same registration: with gap 1 vs 2 they differ,
    # but both start at identity and give finite rigid poses
    np.testing.assert_allclose(poses[0], np.eye(4), atol=1e-9)
    assert np.isfinite(poses).all()
    assert "trajectory: ATE" in capsys.readouterr().out


def test_run_bad_input_exits_2(tmp_path, capsys):
    assert main(["run", "--kitti", str(tmp_path), "--seq", "00"]) == 2
    assert main(["run"]) == 2
    assert main(["run", "--bag", str(tmp_path / "nope")]) == 2
    err = capsys.readouterr().err
    assert err.count("regformer: error:") == 3


def test_eval_table_json_plot_and_pairs(sim_root, tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(["eval", "--kitti", str(sim_root), "--seqs", "04", "--gap", "2", "--weights", "untrained",
               "--out", str(out), "--save-pairs", str(out / "pairs.npz"), "--batch", "2", "--no-progress"])
    assert rc == 0
    text = capsys.readouterr().out
    assert "overall" in text and "RR %" in text and "along / across the true motion" in text
    res = json.loads((out / "eval.json").read_text())
    lv = res["overall"]["levels"]["0"]
    assert "along_mean" in lv and "across_mean" in res["overall"]["levels"]["final"]
    assert lv["pairs"] == FRAMES - 2
    assert (out / "rr_curves.png").stat().st_size > 1000
    z = np.load(out / "pairs.npz")
    seq = KittiSequence(sim_root, "04")
    assert z["i"].tolist() == list(range(FRAMES - 2)) and (z["j"] - z["i"] == 2).all()
    np.testing.assert_allclose(z["T_gt"][1], seq.pair_gt(1, 3), atol=1e-12)
    # the saved pairs recompute the reported numbers independently
    from regformer_ros.metrics import registration_summary
    s = registration_summary(z["T_levels"][:, -1], z["T_gt"])
    assert s["successes"] == lv["successes"]
    fin = res["overall"]["levels"]["final"]   # the pipeline: rejected pairs count as failures
    used = np.where(z["accepted"][:, None, None], z["T_est"], np.nan)
    s = registration_summary(used, z["T_gt"])
    assert s["successes"] == fin["successes"] and fin["accepted"] == int(z["accepted"].sum())
    assert fin["accepted"] + fin["rejected"] == FRAMES - 2
    # with GICP refinement even an untrained network's pairs land within centimetres
    assert fin["successes"] == FRAMES - 2 and fin["rte_mean"] < 0.05
    assert main(["eval", "--kitti", str(sim_root), "--seqs", "99"]) == 2
