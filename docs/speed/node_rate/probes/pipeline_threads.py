#!/usr/bin/env python3
"""Network and GICP on real scans: one after the other in one thread ("seq") against side by
side in two threads, pipelined across scans ("par") -> ms per scan.

The network's work per scan: encode the new scan, BAT + heads against the previous one (its
encoding cached). GICP's: preprocess the new scan, refine from the identity against the
previous one, insert it into a local map and align it there. "par" runs the network on one
thread and GICP on another over the same scans at once; its time per scan is the slower
thread's.

    .venv/bin/python docs/speed/node_rate/probes/pipeline_threads.py 2 2 seq     # torch threads, GICP threads
    .venv/bin/python docs/speed/node_rate/probes/pipeline_threads.py 2 1 par

Needs .cache/real/kitti_raw (scripts/real_drives.sh). Results: docs/speed/node_rate/README.md.
"""
from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")   # as the node runs (before numpy / torch)

import numpy as np  # noqa: E402

REPO = next(p for p in Path(__file__).resolve().parents if (p / "package.xml").is_file())
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("torch_threads", type=int)
    p.add_argument("gicp_threads", type=int)
    p.add_argument("mode", choices=("seq", "par"))
    p.add_argument("--scans", type=int, default=10, help="timed scans (default 10)")
    p.add_argument("--kitti", default=str(REPO / ".cache/real/kitti_raw"),
                   help="KITTI-layout root (sequence 00; its first 12 scans are cycled)")
    args = p.parse_args(argv)

    from regformer_ros.data.kitti import KittiSequence
    from regformer_ros.registration.refine import GeometricRefiner, LocalMap, RefineConfig

    seq = KittiSequence(args.kitti, "00")
    scans = [seq.scan(i)[:, :3].copy() for i in range(min(12, len(seq)))]
    cfg = RefineConfig(threads=args.gicp_threads)
    refiner, local_map = GeometricRefiner(cfg), LocalMap(cfg)
    net = {}
    geo = {"prev": refiner.preprocess(scans[0])}

    def net_setup() -> None:       # in the thread that runs the network, as in the node
        import torch
        from regformer_ros.registration.registrar import Registrar, flush_denormals
        flush_denormals()
        torch.set_num_threads(args.torch_threads)
        reg = Registrar.load()
        reg.register(scans[0], scans[1])
        net["reg"], net["enc"] = reg, reg.encode([scans[0]])[0]

    def net_step(i: int) -> None:
        enc = net["reg"].encode([scans[i % len(scans)]])[0]
        net["reg"].register_encoded(enc, net["enc"])
        net["enc"] = enc

    def gicp_step(i: int) -> None:
        g = refiner.preprocess(scans[i % len(scans)])
        refiner.refine(g, geo["prev"], [("identity", np.eye(4))])
        local_map.insert(g, np.eye(4))
        local_map.align(g, np.eye(4))
        geo["prev"] = g

    n = args.scans
    out = {}
    if args.mode == "seq":
        def work() -> None:
            net_setup()
            for i in range(2):
                net_step(i)
                gicp_step(i)
            t0 = time.perf_counter()
            for i in range(n):
                net_step(i)
                gicp_step(i)
            out["both"] = time.perf_counter() - t0
        th = threading.Thread(target=work)
        th.start()
        th.join()
    else:
        ready, go = threading.Event(), threading.Event()

        def network() -> None:
            net_setup()
            net_step(0)
            ready.set()
            go.wait()
            t0 = time.perf_counter()
            for i in range(n):
                net_step(i)
            out["network"] = time.perf_counter() - t0

        def gicp() -> None:
            gicp_step(0)
            ready.wait()
            go.wait()
            t0 = time.perf_counter()
            for i in range(n):
                gicp_step(i)
            out["gicp"] = time.perf_counter() - t0

        threads = [threading.Thread(target=network), threading.Thread(target=gicp)]
        for t in threads:
            t.start()
        ready.wait()
        time.sleep(0.5)
        go.set()
        for t in threads:
            t.join()
    ms = {k: round(v / n * 1e3, 1) for k, v in out.items()}
    print(f"torch {args.torch_threads} gicp {args.gicp_threads} {args.mode}: "
          f"{max(ms.values()):.1f} ms per scan" + (f" {ms}" if len(ms) > 1 else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
