#!/usr/bin/env python3
"""Per-pair errors on the six real KITTI 00 scans against their reference increments
(``../shared/data/kitti00_frames0-5/reference_increments.txt``), for the network alone and for
the pipeline, in odometry at gap 1 (as the test suite checks: every pair within 0.05 m /
0.1 deg).

    .venv/bin/python benchmarks/real_kitti_check.py [--root ../shared/data/kitti00_frames0-5]
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regformer_ros.cli.main import add_pipeline_arguments, load_pipeline  # noqa: E402
from regformer_ros.data.kitti import KittiSequence, read_reference_increments  # noqa: E402
from regformer_ros.geometry import rotation_angle_deg  # noqa: E402
from regformer_ros.odometry.lanes import NetworkLane  # noqa: E402
from regformer_ros.odometry.odometry import Odometry  # noqa: E402


def err(T, R):
    return float(np.linalg.norm(T[:3, 3] - R[:3, 3])), rotation_angle_deg(T[:3, :3] @ R[:3, :3].T)


def main(argv=None) -> int:
    here = Path(__file__).resolve().parents[1]
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", default=str(here.parent / "shared" / "data" / "kitti00_frames0-5"))
    p.add_argument("--weights", default="default")
    p.add_argument("--device", default="cpu")
    add_pipeline_arguments(p)
    args = p.parse_args(argv)
    seq = KittiSequence(args.root, "00")
    ref = read_reference_increments(Path(args.root) / "reference_increments.txt")
    pipe = load_pipeline(args)
    odo = Odometry(pipe, gap=1)
    lane = NetworkLane(pipe)        # every pair through the network lane (network every_pair)
    print(f"pipeline: {pipe.describe()}")
    print(f"{'pair':>6} {'network m':>10} {'deg':>7} {'pipeline m':>11} {'deg':>7} {'accepted':>9} "
          f"{'sigma x m':>10}")
    worst = [0.0, 0.0]
    net = []
    for i in range(len(seq)):
        step = odo.process(seq.scan(i), int(seq.times[i] * 1e9) + 1, "velodyne")
        if step.job is None:
            continue
        est = lane.register(step.job)
        s = odo.apply(step.job, est)
        R = ref[(i - 1, i)]
        en = err(est.levels[-1], R)
        net.append(en)
        ep = err(s.relative_lidar, R) if s.accepted else (float("nan"), float("nan"))
        worst = [max(worst[0], ep[0]), max(worst[1], ep[1])]
        sig = np.sqrt(s.relative_cov[0, 0]) if s.relative_cov is not None else float("nan")
        print(f"{i - 1}-{i:<4} {en[0]:>10.4f} {en[1]:>7.3f} {ep[0]:>11.4f} {ep[1]:>7.3f} "
              f"{str(s.accepted):>9} {sig:>10.4f}")
    net = np.asarray(net)
    print(f"network alone: RTE mean {net[:, 0].mean():.4f} m (max {net[:, 0].max():.4f}), RRE mean "
          f"{net[:, 1].mean():.4f} deg over {len(net)} pairs (issue 10 target: RTE <= 0.10 m)")
    print(f"worst pipeline pair: {worst[0]:.4f} m, {worst[1]:.4f} deg (target 0.05 m / 0.1 deg)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
