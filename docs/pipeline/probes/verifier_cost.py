#!/usr/bin/env python3
"""Cost of refine + verify per pair: the current verifier (defaults) against the one of
2026-12-17 (fixed 0.3 m inlier distance, untrimmed free space at 0.1, no tilt floor),
interleaved on the same preprocessed pairs, alternating which goes first.

Preprocessing is outside the timing; it now also measures the scan's channel spacing
(``sensors.channel_spacing_deg``, timed on its own here as well).

    .venv/bin/python docs/pipeline/probes/verifier_cost.py --seq .cache/real/kitti_raw:00 \\
        --seq .cache/real/hdl32e:00 --pairs 30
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
from regformer_ros.sensors import channel_spacing_deg  # noqa: E402

#: The verifier of 2026-12-17, as settings of this one.
PREVIOUS = dict(inlier_ring_share=0.0, free_space_trim_sectors=0, max_free_space=0.1,
                tilt_floor_share=0.0)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--seq", action="append", required=True,
                   help="KITTI-layout sequence with poses, ROOT:SEQ; repeatable")
    p.add_argument("--pairs", type=int, default=30, help="gap-1 pairs per sequence (every 2nd)")
    args = p.parse_args(argv)
    new, old = GeometricRefiner(RefineConfig()), GeometricRefiner(RefineConfig(**PREVIOUS))
    for spec in args.seq:
        root, _, s = spec.rpartition(":")
        seq = KittiSequence(root, s)
        t = {"previous": [], "now": [], "spacing": []}
        for i in range(0, min(2 * args.pairs, len(seq) - 1), 2):
            scan_a = clean_points(seq.scan(i))
            t0 = time.perf_counter()
            channel_spacing_deg(scan_a)
            t["spacing"].append(time.perf_counter() - t0)
            a, b = new.preprocess(scan_a), new.preprocess(clean_points(seq.scan(i + 1)))
            seeds = [("reference", seq.pair_gt(i, i + 1)), ("identity", np.eye(4))]
            order = [("previous", old), ("now", new)]
            for name, refiner in order if i % 4 == 0 else order[::-1]:
                a.free = None                  # each builds the target's free-space image
                t0 = time.perf_counter()
                refiner.refine(b, a, seeds)
                t[name].append(time.perf_counter() - t0)
        print(f"{spec}: refine + verify per pair, median of {len(t['now'])}: previous "
              f"{np.median(t['previous']) * 1e3:.1f} ms, now {np.median(t['now']) * 1e3:.1f} "
              f"ms; channel spacing {np.median(t['spacing']) * 1e3:.2f} ms per scan")
    return 0


if __name__ == "__main__":
    sys.exit(main())
