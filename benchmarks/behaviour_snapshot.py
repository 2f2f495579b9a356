#!/usr/bin/env python3
"""Record (or compare against) the transforms the code produces on a fixed set of inputs, bit
for bit: the check that a refactoring changed no behaviour.

Inputs: the six real KITTI scans (gap 1, odometry with deskew-free clouds), 12 scans of a
simulated street (seed 5151) at gap 1 and gap 3, and 6 scans with per-point times (deskew
on). Everything runs eagerly on one thread (GICP too) (``backend="eager"``, one thread) with the weights given
(default: the file recorded with the snapshot), so the compiled artifact plays no part.
Recorded per step: the network's levels, the published relative pose, its covariance, the
accumulated pose and the accepted flag.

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
    out = {}
    for k, (pts, stamp) in enumerate(clouds):
        s = odo.process(pts, stamp, "velodyne")
        out[f"{tag}/{k}/pose_lidar"] = s.pose_lidar
        out[f"{tag}/{k}/pose_cov"] = s.pose_cov
        out[f"{tag}/{k}/accepted"] = np.array(s.accepted)
        if s.target_index is not None:
            if s.relative_lidar is not None:
                out[f"{tag}/{k}/relative_lidar"] = s.relative_lidar
                out[f"{tag}/{k}/relative_cov"] = s.relative_cov
            if s.estimate is not None and s.estimate.levels is not None:
                out[f"{tag}/{k}/levels"] = np.stack(s.estimate.levels)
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
