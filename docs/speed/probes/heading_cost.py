#!/usr/bin/env python3
"""What turning the network's input costs (``Registrar.set_heading``): the network's encode of
real scans with heading 0 and with a heading, interleaved, and the turn itself.

    .venv/bin/python docs/speed/probes/heading_cost.py [--root .cache/real/hdl32e] [--rounds 20]

Run with nothing else on the machine; prints medians in ms.
"""
import argparse
import sys
import time
from pathlib import Path

import numpy as np

HERE = next(p for p in Path(__file__).resolve().parents if (p / "package.xml").is_file())
sys.path.insert(0, str(HERE))

from regformer_ros.data.kitti import KittiSequence  # noqa: E402
from regformer_ros.registration.registrar import Registrar  # noqa: E402
from regformer_ros.sensors import detect_sensor  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--root", default=str(HERE / ".cache" / "real" / "hdl32e"))
    p.add_argument("--seq", default="00")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--heading", type=float, default=124.0)
    p.add_argument("--backend", default="auto")
    args = p.parse_args(argv)
    seq = KittiSequence(args.root, args.seq)
    scans = [seq.scan(i)[:, :3].copy() for i in range(min(len(seq), args.rounds))]
    reg = Registrar.load("default", sensor=detect_sensor(scans[0]).geometry, backend=args.backend)
    print(reg.adapt_to(reg.lidar))
    print(reg.backend_note)
    times = {0.0: [], args.heading: []}
    turn = []
    for k in range(args.rounds):
        cloud = reg.clean(scans[k % len(scans)])
        for h in ((0.0, args.heading) if k % 2 == 0 else (args.heading, 0.0)):
            reg.set_heading(h)
            t0 = time.perf_counter()
            reg.encode([cloud])
            times[h].append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        reg._network_frame(cloud)
        turn.append((time.perf_counter() - t0) * 1e3)
    n = len(scans[0])
    for h, v in times.items():
        print(f"heading {h:+7.1f} deg: encode median {np.median(v):.1f} ms "
              f"(p10 {np.percentile(v, 10):.1f}, p90 {np.percentile(v, 90):.1f}) "
              f"over {len(v)} scans")
    print(f"the turn alone: median {np.median(turn):.3f} ms for about {n} points")
    return 0


if __name__ == "__main__":
    sys.exit(main())
