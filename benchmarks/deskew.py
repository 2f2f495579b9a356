#!/usr/bin/env python3
"""Deskew on rolling-shutter scans: gap-1 pair accuracy with and without motion compensation.

A simulated town driven at about 10 m/s (``--speed``), each scan measured by a sensor that
moves during its 0.1 s sweep (``Simulator.scan_with_times``; ``--stamp`` start or end of the
sweep), registered in odometry (shipped weights, default pipeline): without deskew, with one
pass (the previous velocity) and with two (the default: again with the pair's own motion).
Two references: the same scans without rolling shutter, and the rolling-shutter scans
deskewed with the simulator's true twist. Prints RTE / RRE per pair against the ground truth
and the median deskew time per scan.

    .venv/bin/python benchmarks/deskew.py --frames 60 --seed 8101 --stamp start
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regformer_ros.cli.main import add_pipeline_arguments, load_pipeline  # noqa: E402
from regformer_ros.data.simulate import SimConfig, Simulator  # noqa: E402
from regformer_ros.metrics import registration_summary  # noqa: E402
from regformer_ros.geometry import motion_compensate  # noqa: E402
from regformer_ros.odometry.odometry import Odometry  # noqa: E402


def run(pipe, sim, scans, use_times: bool, **odometry_kw):
    odo = Odometry(pipe, gap=1, deskew=use_times, **odometry_kw)
    est, gt, ms = [], [], []
    for i, (pts, times) in enumerate(scans):
        scan = pipe.admit(pts, int(sim.times[i] * 1e9) + 1, "lidar",
                          times=times if use_times and times is not None else None)
        s = odo.process(scan, scan.stamp_ns, "lidar")
        ms.append(s.deskew_ms)
        if s.target_index is not None:
            est.append(s.relative_lidar if s.accepted else np.full((4, 4), np.nan))
            gt.append(sim.pair_gt(i - 1, i))
    return {**registration_summary(np.stack(est), np.stack(gt)),
            "deskew_ms": float(np.median(ms[3:]))}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--frames", type=int, default=60)
    p.add_argument("--seed", type=int, default=8101, help="town seed (default 8101)")
    p.add_argument("--speed", type=float, default=10.0, help="ego speed, m/s (default 10)")
    p.add_argument("--weights", default="default")
    p.add_argument("--device", default="cpu")
    p.add_argument("--drive", choices=("steady", "braking"), default="steady",
                   help="steady: speed within +-10 %%; braking: stops, starts and sharper turns")
    p.add_argument("--stamp", choices=("start", "end"), default="end",
                   help="where the sweep's stamp lies: end (Velodyne driver, default) or start "
                        "(Ouster)")
    p.add_argument("--no-references", action="store_true",
                   help="skip the static and true-twist rows")
    add_pipeline_arguments(p)
    args = p.parse_args(argv)
    if args.drive == "steady":
        cfg = dict(speed_min=args.speed * 0.9, speed_max=args.speed * 1.1, stop_prob=0.0)
    else:   # braking to a crawl and accelerating again, sharper turns
        cfg = dict(speed_min=1.0, speed_max=args.speed * 1.5, stop_prob=0.5, max_accel=3.0,
                   max_decel=4.0, max_lateral_accel=4.0)
    sim = Simulator(SimConfig(seed=args.seed, frames=args.frames, speed_typical=args.speed,
                              **cfg))
    steps = np.linalg.norm(np.diff(sim.poses_lidar[:, :3, 3], axis=0), axis=1)
    v = steps * sim.config.rate_hz
    print(f"town seed {args.seed}, {args.drive} drive: {args.frames} rolling-shutter scans, "
          f"{steps.mean():.2f} m per scan ({v.mean():.1f} m/s, {v.min():.1f}-{v.max():.1f}; "
          f"largest change {np.abs(np.diff(v)).max() * sim.config.rate_hz:.1f} m/s^2)")
    scans = [sim.scan_with_times(i, stamp=args.stamp) for i in range(args.frames)]
    # references: the same scans without rolling shutter (the floor deskew can reach), and
    # the rolling-shutter scans deskewed to the stamp with the simulator's true twist
    static = [(sim.scan(i), None) for i in range(args.frames)]
    oracle = []
    for i, (pts, times) in enumerate(scans):
        out = pts.copy()
        out[:, :3] = motion_compensate(pts[:, :3], times, sim.sweep_twist(i, args.stamp))
        oracle.append((out, None))
    rows = [("static scans (no rolling shutter)", static, False, {}),
            ("true twist (oracle)", oracle, False, {}),
            ("without deskew", scans, False, {})]
    if args.no_references:
        rows = rows[2:]
    rows += [("with deskew, 1 pass (previous velocity)", scans, True, {"deskew_passes": 1}),
             ("with deskew, 2 passes (default)", scans, True, {"deskew_passes": 2})]
    for name, data, use, kw in rows:
        s = run(load_pipeline(args), sim, data, use, **kw)
        print(f"  {name:40s} gap-1 RR {100 * s['rr']:.1f} %  RTE {s['rte_mean']:.4f} ± "
              f"{s['rte_std']:.4f} m  RRE {s['rre_mean']:.4f} ± {s['rre_std']:.4f} deg  "
              f"(deskew {s['deskew_ms']:.1f} ms per scan)",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
