#!/usr/bin/env python3
"""Per-scan odometry cost of several code versions, measured back to back in one run.

    .venv/bin/python docs/speed/probes/speed_before_after.py --before /tmp/before --rounds 3

Each round runs, one after the other in fresh processes, the same loop for every variant:
``before`` (another checkout of this repository, e.g. ``git worktree add /tmp/before
e2d9506``, imported instead of this one through PYTHONPATH), this checkout with the eager
network, and this checkout with the compiled network (``regformer compile`` must have built
it). The loop is the node's per-scan path: a simulated street (seed 9090, 10 Hz) encoded as
PointCloud2, decoded, admitted, ``Odometry.process`` with refinement (gicp) and the local map;
the first ``--warmup`` scans are not counted. Alternating the variants inside each round
keeps a noisy machine's drift out of the comparison. Prints the median per-scan ms of each
variant and round, and the median over rounds.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
from pathlib import Path

REPO = next(p for p in Path(__file__).resolve().parents if (p / "package.xml").is_file())

CHILD = r"""
import inspect, json, sys, time, resource
import numpy as np
from regformer_ros.data.simulate import SimConfig, Simulator
try:
    from regformer_ros.odometry.odometry import Odometry
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.registrar import Registrar
    from regformer_ros.ros.pointcloud2 import decode_scan, encode
except ImportError:  # a checkout from before the modules moved into subpackages (issue 13)
    from regformer_ros.odometry import Odometry
    from regformer_ros.pipeline import RegistrationPipeline
    from regformer_ros.registrar import Registrar
    from regformer_ros.pointcloud2 import decode_scan, encode
backend, scans, warmup = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
kw = {"backend": backend} if "backend" in inspect.signature(Registrar.load).parameters else {}
t_load = time.perf_counter()
reg = Registrar.load("default", **kw)
t_load = time.perf_counter() - t_load
sim = Simulator(SimConfig(seed=9090, frames=scans + warmup + 1))
msgs = [encode(sim.scan(i), "velodyne", stamp=int(i * 1e8)) for i in range(len(sim))]
pipe = RegistrationPipeline(reg)
odo = Odometry(pipe, gap=1)
ms = []
for i, msg in enumerate(msgs):
    t0 = time.perf_counter()
    dec = decode_scan(msg)
    scan = pipe.admit(dec.xyz, int(i * 1e8), "velodyne")
    step = odo.process(scan, int(i * 1e8), "velodyne")
    if i > warmup:
        ms.append((time.perf_counter() - t0) * 1e3)
print(json.dumps({"median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)),
                  "load_s": t_load, "backend": getattr(reg, "backend", "eager"),
                  "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024}))
"""


def run_variant(pythonpath: str, backend: str, scans: int, warmup: int) -> dict:
    env = dict(os.environ)
    if pythonpath:
        env["PYTHONPATH"] = pythonpath + os.pathsep + env.get("PYTHONPATH", "")
    out = subprocess.run([sys.executable, "-c", CHILD, backend, str(scans), str(warmup)],
                         env=env, capture_output=True, text=True, cwd="/")
    if out.returncode != 0:
        raise SystemExit(f"variant {pythonpath or 'this checkout'} {backend} failed:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--before", default=None,
                    help="another checkout to measure first (e.g. a git worktree of the old commit)")
    ap.add_argument("--rounds", type=int, default=3, help="rounds of all variants (default 3)")
    ap.add_argument("--scans", type=int, default=20, help="timed scans per variant (default 20)")
    ap.add_argument("--warmup", type=int, default=3, help="untimed pairs first (default 3)")
    ap.add_argument("--json", default=None, help="also write the figures here")
    args = ap.parse_args()
    variants = ([("before", args.before, "eager")] if args.before else []) + [
        ("after, eager", str(REPO), "eager"), ("after, compiled", str(REPO), "auto")]
    res = {name: [] for name, _, _ in variants}
    for r in range(args.rounds):
        for name, path, backend in variants:
            fig = run_variant(path, backend, args.scans, args.warmup)
            res[name].append(fig)
            print(f"round {r + 1}  {name:16s} {fig['median_ms']:7.1f} ms per scan (p90 "
                  f"{fig['p90_ms']:.1f}; backend {fig['backend']}; load {fig['load_s']:.1f} s; "
                  f"peak RSS {fig['peak_rss_mb']:.0f} MB)", flush=True)
    print("median over rounds:")
    for name, figs in res.items():
        print(f"  {name:16s} {statistics.median(f['median_ms'] for f in figs):7.1f} ms per scan")
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
