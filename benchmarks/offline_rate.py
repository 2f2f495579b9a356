#!/usr/bin/env python3
"""Offline, as fast as it goes: the node's two lanes against KISS-ICP over the same scans.

Both read the same scans from memory (a KITTI-layout sequence, loaded first), one after the
other, alternating per round (this machine drifts about 2x within minutes):

- ``regformer``: what ``regformer run --network realtime`` runs: the tracking lane on every
  scan in this process (one small_gicp thread), the network lane in its own process taking
  the newest gap pair whenever it is free (shipped weights, the backend ``auto`` finds);
- ``kiss``: KISS-ICP 1.3 (pip, its default config, its own threads) frame after frame.

Printed per round: ms per frame (wall time of the whole sequence / frames), the trajectory's
ATE against the sequence's poses, and for regformer the share of the gap pairs the network
lane answered and their RR. JSON to ``--json``.

    .venv/bin/pip install -r benchmarks/requirements.txt       # kiss-icp, once
    .venv/bin/python benchmarks/offline_rate.py --kitti .cache/real/kitti_raw --rounds 2
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def run_regformer(scans, stamps, gap: int, lane_threads: int, track_threads: int) -> dict:
    from regformer_ros import blas  # noqa: F401
    from regformer_ros.odometry.lane_process import LaneProcess, LaneSpec
    from regformer_ros.odometry.odometry import Odometry
    from regformer_ros.odometry.runner import run_odometry
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.refine import RefineConfig
    from regformer_ros.sensors import detect_sensor

    sensor = detect_sensor(scans[0][:, :3]).geometry
    tracking = RegistrationPipeline(None, seeds=("prior", "identity"),
                                    refine_config=RefineConfig(threads=track_threads))
    odo = Odometry(tracking, gap=gap)
    lane = LaneProcess(LaneSpec(sensor=sensor, torch_threads=lane_threads, nice=10),
                       on_result=lambda *a: None)
    try:
        info = lane.wait_ready(600)
        frames = [(i, s, "velodyne", p) for i, (s, p) in enumerate(zip(stamps, scans))]
        t0 = time.perf_counter()
        rec = run_odometry(odo, frames, progress=False, lane=lane, drain_s=0.0)
        wall = time.perf_counter() - t0
    finally:
        lane.close()
    return {"wall_s": wall, "poses": rec.poses, "pairs": rec.pairs, "rel_est": rec.rel_est,
            "offered": rec.offered, "backend": info["backend"],
            "verified": int(rec.verified.sum())}


def run_kiss(scans) -> dict:
    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP

    cfg = KISSConfig()
    cfg.data.max_range = 100.0
    cfg.data.deskew = False
    cfg.mapping.voxel_size = cfg.data.max_range / 100.0
    kiss = KissICP(cfg)
    poses = []
    pts64 = [np.ascontiguousarray(s[:, :3], dtype=np.float64) for s in scans]
    t0 = time.perf_counter()
    for p in pts64:
        kiss.register_frame(p, np.zeros(len(p)))
        poses.append(np.array(kiss.last_pose))
    return {"wall_s": time.perf_counter() - t0, "poses": np.stack(poses)}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--kitti", required=True, help="KITTI-layout root (sequence --seq, with poses)")
    p.add_argument("--seq", default="00")
    p.add_argument("--gap", type=int, default=1, help="the network lane's gap (default 1)")
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--lane-threads", type=int, default=1, help="torch threads of the lane")
    p.add_argument("--track-threads", type=int, default=1, help="small_gicp threads of tracking")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)

    from regformer_ros.data.kitti import KittiSequence
    from regformer_ros.geometry import invert_transform
    from regformer_ros.metrics import ate_rmse, registration_summary

    seq = KittiSequence(args.kitti, args.seq)
    scans = [seq.scan(i) for i in range(len(seq))]
    stamps = [int(round(seq.times[i] * 1e9)) for i in range(len(seq))]
    gt = invert_transform(seq.poses_lidar[0]) @ seq.poses_lidar
    out = []
    for r in range(args.rounds):
        order = ("regformer", "kiss") if r % 2 == 0 else ("kiss", "regformer")
        got = {}
        for who in order:
            res = (run_regformer(scans, stamps, args.gap, args.lane_threads, args.track_threads)
                   if who == "regformer" else run_kiss(scans))
            ms = 1e3 * res["wall_s"] / len(scans)
            row = {"round": r, "node": who, "ms_per_frame": ms,
                   "ate_m": float(ate_rmse(gt, res["poses"]))}
            if who == "regformer":
                T_gt = np.stack([invert_transform(gt[i]) @ gt[j] for i, j in res["pairs"]]) \
                    if len(res["pairs"]) else np.zeros((0, 4, 4))
                s = registration_summary(res["rel_est"], T_gt) if len(T_gt) else {"rr": 0.0}
                row.update(pairs=len(res["pairs"]), offered=res["offered"],
                           pair_share=len(res["pairs"]) / max(res["offered"], 1),
                           pair_rr=s["rr"], backend=res["backend"], verified=res["verified"])
            got[who] = row
            out.append(row)
            extra = (f"; network lane {row['pairs']} of {row['offered']} gap-{args.gap} pairs "
                     f"({100 * row['pair_share']:.0f} %), RR {100 * row['pair_rr']:.1f} %, "
                     f"backend {row['backend']}" if who == "regformer" else "")
            print(f"round {r} {who:9s} {ms:6.1f} ms per frame, ATE {row['ate_m']:.3f} m{extra}",
                  flush=True)
        print(f"round {r} regformer / kiss: x{got['regformer']['ms_per_frame'] / got['kiss']['ms_per_frame']:.2f} "
              "per frame", flush=True)
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
