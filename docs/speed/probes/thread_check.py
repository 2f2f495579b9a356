#!/usr/bin/env python3
"""Why the node loads and runs the network in one thread: the per-scan cost by thread layout.

    .venv/bin/python docs/speed/probes/thread_check.py [--backend auto|eager] [--scans 8]

Each layout runs in a fresh process (``regformer bench``'s odometry loop, simulated street):
  same-thread   load the registrar and run odometry in the main thread;
  other-thread  load it in the main thread, run odometry in a second thread (what the node
                did before issue 11: loaded in ``__init__``, ran in its worker thread);
  worker-only   load and run both in a second thread (what the node does now).
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys

CHILD = r"""
import json, sys, threading
from regformer_ros.cli.bench import bench_odometry
from regformer_ros.registration.refine import RefineConfig
from regformer_ros.registration.registrar import Registrar
layout, backend, scans = sys.argv[1], sys.argv[2], int(sys.argv[3])
out = {}
def load():
    out["reg"] = Registrar.load("default", backend=backend)
def run():
    out["fig"] = bench_odometry(out["reg"], "gicp", RefineConfig(), scans, 2)
def both():
    load(); run()
if layout == "same-thread":
    both()
elif layout == "other-thread":
    load(); t = threading.Thread(target=run); t.start(); t.join()
else:
    t = threading.Thread(target=both); t.start(); t.join()
f = out["fig"]
print(json.dumps({"backend": out["reg"].backend, **{k: f[k] for k in
                  ("scan_ms", "encoder_ms", "bat_heads_ms", "refine_preprocess_ms", "refine_ms")}}))
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", default="auto", choices=("auto", "eager", "aoti"))
    ap.add_argument("--scans", type=int, default=8)
    args = ap.parse_args()
    for layout in ("same-thread", "other-thread", "worker-only"):
        r = subprocess.run([sys.executable, "-c", CHILD, layout, args.backend, str(args.scans)],
                           capture_output=True, text=True)
        if r.returncode:
            print(r.stderr[-2000:], file=sys.stderr)
            return 1
        f = json.loads(r.stdout.strip().splitlines()[-1])
        print(f"{layout:13s} backend {f['backend']:5s}  scan {f['scan_ms']:6.1f} ms  (encoder "
              f"{f['encoder_ms']:.1f}, BAT + heads {f['bat_heads_ms']:.1f}, GICP "
              f"{f['refine_preprocess_ms'] + f['refine_ms']:.1f})", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
