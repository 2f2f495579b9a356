#!/usr/bin/env python3
"""How to split 2 cores between the network and GICP: sequential vs overlapped, measured.

    .venv/bin/python docs/speed/probes/overlap_check.py [--rounds 3]

Per scan the network (encode the new scan + BAT and heads, target cached) and the GICP
preprocessing of the new scan are independent. Timed, median of 15 each, in one process:
  sequential   preprocessing (2 small_gicp threads), then the network (2 torch threads);
  overlapped   preprocessing (1 thread) in a second thread while the encoder runs on 1 torch
               thread, then BAT + heads on 2;
and the single stages at 1 and 2 threads. (Overlapping with 2 GICP threads while torch runs
on 2 made both 15x slower for the rest of the process: two OpenMP runtimes spinning against
each other; it is not run here.)
"""
from __future__ import annotations

import argparse
import statistics
import sys
from concurrent.futures import ThreadPoolExecutor


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=3)
    args = ap.parse_args()
    import torch

    from regformer_ros.cli.bench import _sim_pair, time_ms
    from regformer_ros.registration.pipeline import clean_points
    from regformer_ros.registration.refine import GeometricRefiner, RefineConfig
    from regformer_ros.registration.registrar import Registrar

    reg = Registrar.load("default")
    a, b, _ = _sim_pair()
    a, b = clean_points(a, 100), clean_points(b, 100)
    r1, r2 = GeometricRefiner(RefineConfig(threads=1)), GeometricRefiner(RefineConfig(threads=2))
    pool = ThreadPoolExecutor(1)
    eb = reg.encode([b])[0]

    def timed(fn):
        return statistics.median(time_ms(fn, 15, 3))

    def sequential():
        r2.preprocess(a)
        reg.register_encoded(reg.encode([a])[0], eb)

    def overlapped():
        torch.set_num_threads(1)
        f = pool.submit(r1.preprocess, a)
        e = reg.encode([a])[0]
        torch.set_num_threads(2)
        f.result()
        reg.register_encoded(e, eb)

    def encode_1_thread():
        torch.set_num_threads(1)
        reg.encode([a])
        torch.set_num_threads(2)

    print(f"network backend: {reg.backend}")
    for r in range(args.rounds):
        print(f"round {r + 1}: sequential {timed(sequential):.1f} ms, overlapped "
              f"{timed(overlapped):.1f} ms | GICP preprocessing 1 / 2 threads "
              f"{timed(lambda: r1.preprocess(a)):.1f} / {timed(lambda: r2.preprocess(a)):.1f} ms, "
              f"encoder 1 / 2 threads {timed(encode_1_thread):.1f} / "
              f"{timed(lambda: reg.encode([a])):.1f} ms, BAT + heads "
              f"{timed(lambda: reg.register_encoded(eb, eb)):.1f} ms", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
