#!/usr/bin/env python3
"""Record (or compare against) the transforms the code produces on a fixed set of inputs, bit
for bit: the check that a refactoring changed no behaviour.

Inputs: the six real KITTI scans (gap 1, odometry with deskew-free clouds), 12 scans of a
simulated street (seed 5151) at gap 1 and gap 3, and 6 scans with per-point times (deskew
on). Everything runs eagerly on one thread (GICP too) (``backend="eager"``, one thread) with the weights given
(default: the file recorded with the snapshot), so the compiled artifact plays no part.
Recorded per step (since issue 33: the two lanes, every gap pair through the network lane):
the tracking lane's pose, covariance, base pose, twist and its outage covariance, verdict,
reason, re-anchoring, outage time, the scan it was tracked from and its step; the network
lane's pair (which scans, published or not, re-anchoring), its relative pose and covariance,
the network's levels; and the odometry's counters, over stream scenarios too: an outage of
noise scans with a 3 s stamp gap and a stamp going backwards (gap 1 and 3), a tilted offset
mount, pairs mode at gap 2, and two deskew passes. (Snapshots recorded before issue 33 came
from the serial pipeline and no longer compare.)

    .venv/bin/python benchmarks/behaviour_snapshot.py record .cache/behaviour_before.npz
    .venv/bin/python benchmarks/behaviour_snapshot.py compare .cache/behaviour_before.npz
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from _snapshot import record_or_compare  # noqa: E402  (benchmarks/, beside this file)
# the weights the snapshot before the redesign was recorded with (v3, the default then)
DEFAULT_WEIGHTS = REPO / "docs" / "training_runs" / "sim_v3" / "regformer_synthetic_v3.pt"


def _steps(odo, clouds, tag):
    """Run ``clouds`` [(points, stamp_ns)] through ``odo`` and every gap pair through the
    network lane (``every_pair``) -> the recorded arrays of each step and each pair (a scan
    the odometry refuses records its rejection kind and reason instead)."""
    from regformer_ros.odometry.lanes import NetworkLane
    from regformer_ros.odometry.odometry import ScanRejected

    lane = NetworkLane(odo.pipeline)
    out = {}
    for k, (pts, stamp) in enumerate(clouds):
        try:
            s = odo.process(pts, stamp, "velodyne")
        except ScanRejected as e:
            out[f"{tag}/{k}/refused"] = np.array(f"{e.kind}: {e.reason}")
            continue
        out[f"{tag}/{k}/pose_lidar"] = s.pose_lidar
        out[f"{tag}/{k}/pose_cov"] = s.pose_cov
        out[f"{tag}/{k}/accepted"] = np.array(s.accepted)
        out[f"{tag}/{k}/pose"] = s.pose
        out[f"{tag}/{k}/twist"] = s.twist
        out[f"{tag}/{k}/reason"] = np.array(s.reason)
        out[f"{tag}/{k}/reanchored"] = np.array(s.reanchored)
        out[f"{tag}/{k}/outage_s"] = np.array(s.outage_s)
        out[f"{tag}/{k}/target_index"] = np.array(-1 if s.target_index is None
                                                  else s.target_index)
        if s.twist_cov is not None:
            out[f"{tag}/{k}/twist_cov"] = s.twist_cov
        if s.relative_lidar is not None:
            out[f"{tag}/{k}/relative_lidar"] = s.relative_lidar
            out[f"{tag}/{k}/relative_cov"] = s.relative_cov
        if s.job is None:
            continue
        p = odo.apply(s.job, lane.register(s.job))
        out[f"{tag}/{k}/pair"] = np.array([p.target_index, p.source_index, p.accepted,
                                           p.reanchored])
        out[f"{tag}/{k}/pair_reason"] = np.array(p.reason)
        if p.relative_lidar is not None:
            out[f"{tag}/{k}/pair_relative_lidar"] = p.relative_lidar
            out[f"{tag}/{k}/pair_relative_cov"] = p.relative_cov
        if p.estimate is not None and p.estimate.levels is not None:
            out[f"{tag}/{k}/levels"] = np.stack(p.estimate.levels)
    out[f"{tag}/counters"] = np.array([odo.n_rejected, odo.n_reanchored, odo.map.n_aligned,
                                       odo.map.n_restarts, odo.n_pairs, odo.n_pairs_accepted,
                                       odo.n_pairs_inconsistent, odo.n_pairs_reanchored,
                                       odo.n_frames])
    return out


def snapshot(weights) -> dict:
    import torch

    from regformer_ros.data.kitti import KittiSequence
    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.odometry.odometry import Odometry
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.refine import RefineConfig
    from regformer_ros.registration.registrar import Registrar

    torch.set_num_threads(1)
    reg = Registrar.load(str(weights), backend="eager")
    one = RefineConfig(threads=1)          # small_gicp's parallel sums vary in the last bits

    def Pipe(**kw):
        return RegistrationPipeline(reg, refine_config=one, **kw)

    out = {}
    real = KittiSequence(REPO.parent / "shared" / "data" / "kitti00_frames0-5", "00")
    clouds = [(real.scan(i), int(real.times[i] * 1e9) + 1) for i in range(len(real))]
    out.update(_steps(Odometry(Pipe(), gap=1), clouds, "real_gap1"))
    sim = Simulator(SimConfig(seed=5151, frames=12))
    clouds = [(sim.scan(i), int(sim.times[i] * 1e9)) for i in range(len(sim))]
    out.update(_steps(Odometry(Pipe(), gap=1), clouds, "sim_gap1"))
    out.update(_steps(Odometry(Pipe(), gap=3), clouds, "sim_gap3"))
    out.update(_steps(Odometry(Pipe(refine="none"), gap=3), clouds,
                      "sim_gap3_network"))
    timed = []
    for i in range(6):
        pts, t = sim.scan_with_times(i)
        timed.append((np.concatenate([pts, t[:, None].astype(np.float32)], 1),
                      int(sim.times[i] * 1e9)))
    odo = Odometry(Pipe(), gap=1)
    out.update(_steps(odo, [(p, s) for p, s in timed], "sim_timed"))
    # an outage: scans 4-6 are noise that cannot verify (rejected, then re-anchored or
    # resumed); a stamp gap of 3 s before scan 9; a stamp that goes backwards at scan 10
    rng = np.random.default_rng(24)
    noise = [np.concatenate([rng.uniform(-30, 30, (20000, 3)),
                             rng.uniform(0, 1, (20000, 1))], 1).astype(np.float32)
             for _ in range(3)]
    stream = []
    for k, (pts, st) in enumerate(clouds):
        if 4 <= k <= 6:
            pts = noise[k - 4]
        st = st + (3_000_000_000 if k >= 9 else 0)
        if k == 10:
            st = stream[-1][1] - 1_000_000
        stream.append((pts, st))
    out.update(_steps(Odometry(Pipe(), gap=1), stream, "sim_outage"))
    out.update(_steps(Odometry(Pipe(), gap=3), stream, "sim_outage_gap3"))
    # a tilted, offset mount (levelled by the pipeline), and the odometry without the map
    E = np.eye(4)
    c, s_ = np.cos(0.2), np.sin(0.2)
    E[:3, :3] = [[c, 0, s_], [0, 1, 0], [-s_, 0, c]]
    E[:3, 3] = [1.2, -0.3, 1.8]
    out.update(_steps(Odometry(Pipe(), gap=1, extrinsic=E), clouds, "sim_mount"))
    out.update(_steps(Odometry(Pipe(odometry="pairs"), gap=2), clouds, "sim_pairs_gap2"))
    out.update(_steps(Odometry(Pipe(), gap=1, deskew_passes=2),
                      [(p, s) for p, s in timed], "sim_timed_two_passes"))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("mode", choices=("record", "compare"))
    p.add_argument("file")
    p.add_argument("--weights", default=str(DEFAULT_WEIGHTS))
    args = p.parse_args(argv)
    return record_or_compare(args.mode, args.file, snapshot(args.weights))


if __name__ == "__main__":
    sys.exit(main())
