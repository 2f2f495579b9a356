#!/usr/bin/env python3
"""What the free-space check costs: GICP refinement + verification of real pairs with it
(``max_free_space`` default) and without (1 = off), interleaved pair by pair on the same
scans, so machine drift hits both alike. Each refiner preprocesses the scans itself, so the
target's free-space image (built once per scan, at its first verification) is inside the
timed call, as it is in odometry.

    .venv/bin/python docs/pipeline/probes/free_space_cost.py --seq .cache/real/kitti_raw:00 --pairs 40
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(next(p for p in Path(__file__).resolve().parents if (p / "package.xml").is_file())))

from regformer_ros.data.kitti import KittiSequence  # noqa: E402
from regformer_ros.registration.pipeline import clean_points  # noqa: E402
from regformer_ros.registration.refine import GeometricRefiner, RefineConfig  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", required=True, help="ROOT:SEQ with poses")
    p.add_argument("--pairs", type=int, default=40)
    args = p.parse_args(argv)
    root, _, s = args.seq.rpartition(":")
    seq = KittiSequence(root, s)
    on, off = GeometricRefiner(RefineConfig()), GeometricRefiner(
        RefineConfig(max_free_space=1.0))
    ms = {"on": [], "off": []}
    for i in range(min(args.pairs, len(seq) - 1)):
        gt = seq.pair_gt(i, i + 1)
        for name, r in (("off", off), ("on", on)) if i % 2 else (("on", on), ("off", off)):
            a, b = r.preprocess(clean_points(seq.scan(i))), r.preprocess(
                clean_points(seq.scan(i + 1)))
            t0 = time.perf_counter()
            res = r.refine(b, a, [("gt", gt)])
            assert res.best is not None
            ms[name].append((time.perf_counter() - t0) * 1e3)
    for name in ("off", "on"):
        v = np.array(ms[name])
        print(f"free space {name:>3}: refine + verify per pair, target image built in it: "
              f"median {np.median(v):.1f} ms, mean {v.mean():.1f} ms ({len(v)} pairs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
