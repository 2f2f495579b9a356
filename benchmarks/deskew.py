#!/usr/bin/env python3
"""Deskew on rolling-shutter scans: gap-1 pair accuracy with and without motion compensation.

A simulated town driven at about 10 m/s (``--speed``), each scan measured by a sensor that
moves during its 0.1 s sweep (``Simulator.scan_with_times``), registered in odometry (shipped
weights, default pipeline) twice: with the per-point times and ``Odometry(deskew=True)``
(experimental, off by default) and without. Prints RTE / RRE per pair against the ground
truth.

    .venv/bin/python benchmarks/deskew.py --frames 60 --seed 8101
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regformer_ros.cli.main import add_pipeline_arguments, load_pipeline  # noqa: E402
from regformer_ros.data.simulate import SimConfig, Simulator  # noqa: E402
from regformer_ros.metrics import registration_summary  # noqa: E402
from regformer_ros.odometry import Odometry  # noqa: E402


def run(pipe, sim, scans, use_times: bool):
    odo = Odometry(pipe, gap=1, deskew=use_times)
    est, gt = [], []
    for i, (pts, times) in enumerate(scans):
        scan = pipe.admit(pts, int(sim.times[i] * 1e9) + 1, "lidar",
                          times=times if use_times else None)
        s = odo.process(scan, scan.stamp_ns, "lidar")
        if s.target_index is not None:
            est.append(s.relative_lidar if s.accepted else np.full((4, 4), np.nan))
            gt.append(sim.pair_gt(i - 1, i))
    return registration_summary(np.stack(est), np.stack(gt))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--seed", type=int, default=8101, help="town seed (default 8101)")
    p.add_argument("--speed", type=float, default=10.0, help="ego speed, m/s (default 10)")
    p.add_argument("--weights", default="default")
    p.add_argument("--device", default="cpu")
    add_pipeline_arguments(p)
    args = p.parse_args(argv)
    sim = Simulator(SimConfig(seed=args.seed, frames=args.frames, speed_min=args.speed * 0.9,
                              speed_max=args.speed * 1.1, speed_typical=args.speed,
                              stop_prob=0.0))
    steps = np.linalg.norm(np.diff(sim.poses_lidar[:, :3, 3], axis=0), axis=1)
    print(f"town seed {args.seed}: {args.frames} rolling-shutter scans, {steps.mean():.2f} m "
          f"per scan ({steps.mean() * sim.config.rate_hz:.1f} m/s)")
    scans = [sim.scan_with_times(i) for i in range(args.frames)]
    for name, use in (("without deskew", False), ("with deskew", True)):
        s = run(load_pipeline(args), sim, scans, use)
        print(f"  {name:15s} gap-1 RR {100 * s['rr']:.1f} %  RTE {s['rte_mean']:.4f} ± "
              f"{s['rte_std']:.4f} m  RRE {s['rre_mean']:.4f} ± {s['rre_std']:.4f} deg")
    return 0


if __name__ == "__main__":
    sys.exit(main())
