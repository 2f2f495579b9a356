#!/usr/bin/env python3
"""A reference that hardly drifts, for a real drive: every scan registered to an anchor scan.

The real drives' reference poses (``../shared/data/README.md``) are registration *chains*:
one GICP pair after the other, so their errors add up along the drive like any odometry's.
A covariance check of the odometry against them measures both drifts at once. This script
writes a reference with far less of it:

- anchor scans every ``--anchor-every`` scans (0, N, 2N, ...), each registered directly to
  the one before (a short chain of ``len / N`` links instead of ``len``);
- every scan registered directly to its nearest anchor (GICP, small_gicp, started from the
  original reference), so its error is one registration's, not an accumulated one;
- every scan registered to its second-nearest anchor as well: the two estimates disagree by
  about this reference's own error, printed per axis (RMS) and saved next to the poses
  (``reference_sigma.txt``, the ``--ref-sigma`` of ``covariance_calibration.py``);
- the original reference's drift against this one, per axis.

A registration with fewer than ``--min-inliers`` inliers is printed as a PROBLEM and the
script exits 1 (the poses are still written); scans whose two anchors' estimates disagree by
more than ``--max-disagreement`` are listed, and their disagreement is part of the RMS above.

    .venv/bin/python benchmarks/anchored_reference.py --seq .cache/real/hdl32e:00 \\
        --out .cache/real_anchored/hdl32e
    .venv/bin/python benchmarks/anchored_reference.py --seq .cache/real/kitti_raw:00 \\
        --out .cache/real_anchored/kitti_raw

The output is a KITTI root (sequence ``00``; scans linked, stamps and calib copied) to give
to ``covariance_calibration.py --seq OUT:00``.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
from pathlib import Path
from typing import Optional

import numpy as np
import small_gicp

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regformer_ros.data.kitti import (KittiSequence, cam_to_lidar_poses,  # noqa: E402
                                      lidar_to_cam_poses, read_poses, write_calib, write_poses)
from regformer_ros.geometry import invert_transform, pose_difference  # noqa: E402

AXES = ("x", "y", "z", "rotX", "rotY", "rotZ")


class DirectGICP:
    """Direct GICP between scans of one sequence (each preprocessed once while kept)."""

    def __init__(self, seq: KittiSequence, voxel: float, max_dist: float, fine_dist: float,
                 threads: int):
        self.seq, self.voxel, self.threads = seq, voxel, threads
        self.dists = [max_dist] + ([fine_dist] if fine_dist else [])
        self._cache = {}

    def cloud(self, i: int):
        if i not in self._cache:
            pts = self.seq.scan(i)[:, :3].astype(np.float64)
            pts = pts[np.isfinite(pts).all(axis=1)]
            self._cache[i] = small_gicp.preprocess_points(
                pts, downsampling_resolution=self.voxel, num_threads=self.threads)
        return self._cache[i]

    def keep_only(self, keep) -> None:
        """Drop the preprocessed scans not in ``keep``."""
        for i in [i for i in self._cache if i not in keep]:
            del self._cache[i]

    def register(self, target: int, source: int, init: np.ndarray):
        """(4, 4) T_target_source, inlier count."""
        tgt, tree = self.cloud(target)
        src, _ = self.cloud(source)
        for dist in self.dists:         # coarse, then fine from the coarse result
            r = small_gicp.align(tgt, src, tree, init_T_target_source=init,
                                 registration_type="GICP", max_correspondence_distance=dist,
                                 num_threads=self.threads, max_iterations=64)
            init = np.asarray(r.T_target_source)
        return init, int(r.num_inliers)


def anchored_poses(seq: KittiSequence, every: int, voxel: float, max_dist: float,
                   fine_dist: float, threads: int, min_inliers: int,
                   start: Optional[np.ndarray] = None):
    """-> (N, 4, 4) poses in scan 0's frame, (N, 6) disagreement of the two anchors' estimates
    (NaN where a scan has one anchor only), list of problems. ``start`` (N, 4, 4): the
    trajectory every registration starts from (default: the sequence's reference)."""
    ref = seq.poses_lidar if start is None else start
    N = len(seq)
    reg = DirectGICP(seq, voxel, max_dist, fine_dist, threads)
    anchors = list(range(0, N, every))
    if N - 1 - anchors[-1] > every // 2:
        anchors.append(N - 1)
    problems = []
    A = {0: np.eye(4)}
    for a, b in zip(anchors, anchors[1:]):
        init = invert_transform(ref[a]) @ ref[b]
        T, inl = reg.register(a, b, init)
        if inl < min_inliers:
            problems.append(f"anchor link {a} -> {b}: {inl} inliers")
        A[b] = A[a] @ T
    poses = np.empty((N, 4, 4))
    dis = np.full((N, 6), np.nan)
    for k in range(N):
        order = sorted(anchors, key=lambda a: (abs(a - k), a))
        est = []
        for a in order[:2]:
            if a == k:
                est.append(A[a])
                continue
            T, inl = reg.register(a, k, invert_transform(ref[a]) @ ref[k])
            if inl < min_inliers:
                problems.append(f"scan {k} -> anchor {a}: {inl} inliers")
            est.append(A[a] @ T)
        poses[k] = est[0]
        if len(est) == 2 and order[0] != k:
            dis[k] = pose_difference(est[1], est[0])
        reg.keep_only(set(anchors) | {k})
    return poses, dis, problems


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", required=True, metavar="ROOT:SEQ", help="the drive and its reference")
    p.add_argument("--out", required=True, help="output KITTI root (sequence 00)")
    p.add_argument("--anchor-every", type=int, default=40, help="scans between anchors (40)")
    p.add_argument("--voxel", type=float, default=0.25, help="GICP voxel size, m (0.25)")
    p.add_argument("--max-dist", type=float, default=1.0,
                   help="GICP correspondence distance, m (1.0)")
    p.add_argument("--fine-dist", type=float, default=0.3,
                   help="then again from that result with this distance, m (0.3; 0 = once)")
    p.add_argument("--min-inliers", type=int, default=3000,
                   help="fewer GICP inliers is a failed registration (3000)")
    p.add_argument("--max-disagreement", type=float, nargs=2, default=[0.10, 0.5],
                   metavar=("M", "DEG"),
                   help="list the scans whose two anchors' estimates disagree by more "
                        "(0.10 m, 0.5 deg)")
    p.add_argument("--start-from", default=None, metavar="TRAJ",
                   help="also start every registration from this trajectory (KITTI rows, as "
                        "regformer run writes) and print how far the result differs: GICP "
                        "that converges gives the same poses from any start near them")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    root, _, sid = args.seq.rpartition(":")
    seq = KittiSequence(root, sid)
    if not seq.has_ground_truth:
        p.error(f"{args.seq} has no reference poses to start from")
    poses, dis, problems = anchored_poses(seq, args.anchor_every, args.voxel, args.max_dist,
                                          args.fine_dist, args.threads, args.min_inliers)
    ok = np.isfinite(dis).all(axis=1)
    bad = [k for k in np.flatnonzero(ok)
           if np.linalg.norm(dis[k, :3]) > args.max_disagreement[0]
           or np.degrees(np.linalg.norm(dis[k, 3:])) > args.max_disagreement[1]]
    large = [f"scan {k}: the two anchors disagree by {np.linalg.norm(dis[k, :3]):.3f} m, "
             f"{np.degrees(np.linalg.norm(dis[k, 3:])):.2f} deg" for k in bad]
    rms = np.sqrt(np.nanmean(dis[ok] ** 2, axis=0))
    # one estimate's own error: the two estimates' difference holds two of them
    sigma = rms / np.sqrt(2.0)
    drift = np.array([pose_difference(invert_transform(seq.poses_lidar[0]) @ seq.poses_lidar[k],
                                      poses[k]) for k in range(len(seq))])
    print(f"{args.seq}: {len(seq)} scans, anchors every {args.anchor_every}")
    print("  two anchors' estimates, RMS difference per axis (m, deg): "
          + " ".join(f"{a} {v if i < 3 else np.degrees(v):.4f}"
                     for i, (a, v) in enumerate(zip(AXES, rms))))
    print(f"  -> this reference's own sigma: {np.linalg.norm(sigma[:3]) / np.sqrt(3):.4f} m, "
          f"{np.degrees(np.linalg.norm(sigma[3:]) / np.sqrt(3)):.4f} deg per axis (RMS over axes)")
    worst = np.abs(drift).max(axis=0)
    worst[3:] = np.degrees(worst[3:])
    print("  the original reference minus this one, largest over the drive (m, deg): "
          + " ".join(f"{a} {v:.3f}" for a, v in zip(AXES, worst)))
    print(f"  {len(large)} of {int(ok.sum())} scans beyond --max-disagreement "
          f"{args.max_disagreement[0]} m / {args.max_disagreement[1]} deg"
          + "".join(f"\n    {line}" for line in large))
    start_diff = None
    if args.start_from:
        T = cam_to_lidar_poses(read_poses(args.start_from), seq.Tr)
        if len(T) != len(seq):
            p.error(f"--start-from has {len(T)} poses, the sequence {len(seq)} scans")
        other, _, _ = anchored_poses(seq, args.anchor_every, args.voxel, args.max_dist,
                                     args.fine_dist, args.threads, args.min_inliers,
                                     start=invert_transform(T[0]) @ T)
        diff = np.array([pose_difference(o, q) for o, q in zip(other, poses)])
        start_diff = [float(np.linalg.norm(diff[:, :3], axis=1).max()),
                      float(np.degrees(np.linalg.norm(diff[:, 3:], axis=1).max()))]
        gap = np.array([pose_difference(invert_transform(T[0]) @ T[k], poses[k])
                        for k in range(len(seq))])
        print(f"  started from {args.start_from} (itself up to "
              f"{np.linalg.norm(gap[:, :3], axis=1).max():.3f} m / "
              f"{np.degrees(np.linalg.norm(gap[:, 3:], axis=1).max()):.2f} deg away): the poses "
              f"differ by at most {start_diff[0]:.4f} m / {start_diff[1]:.4f} deg")
    for line in problems:
        print("  PROBLEM:", line)
    out = Path(args.out)
    d = out / "sequences" / "00"
    if d.is_dir():
        shutil.rmtree(d)
    (d / "velodyne").mkdir(parents=True)
    for k, path in enumerate(seq.scan_paths):
        os.symlink(Path(path).resolve(), d / "velodyne" / f"{k:06d}.bin")
    shutil.copy(seq.dir / "times.txt", d / "times.txt")
    write_calib(d / "calib.txt", seq.Tr)
    write_poses(out / "poses" / "00.txt", lidar_to_cam_poses(poses, seq.Tr))
    s1 = [float(np.linalg.norm(sigma[:3]) / np.sqrt(3)),
          float(np.degrees(np.linalg.norm(sigma[3:]) / np.sqrt(3)))]
    (out / "reference_sigma.txt").write_text(f"{s1[0]:.5f} {s1[1]:.5f}\n")
    res = {"seq": args.seq, "anchor_every": args.anchor_every, "voxel": args.voxel,
           "max_dist": args.max_dist, "two_anchor_rms": rms.tolist(), "sigma": s1,
           "original_minus_anchored_max": np.abs(drift).max(axis=0).tolist(),
           "original_minus_anchored": drift.tolist(), "problems": problems,
           "beyond_max_disagreement": large, "start_from": args.start_from,
           "start_from_max_difference_m_deg": start_diff}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
    print(f"wrote {out} (sequence 00){'; ' + args.json if args.json else ''}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
