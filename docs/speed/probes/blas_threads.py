#!/usr/bin/env python3
"""The torch encoder of one real HDL-32E scan, alone and right after a numpy (N, 3) @ (3, 3)
product, with numpy's OpenBLAS on one thread (``regformer_ros.blas``, the default) or on the
count ``OPENBLAS_NUM_THREADS`` gives (2 = OpenBLAS's own default here, one per core).

    .venv/bin/python docs/speed/probes/blas_threads.py
    OPENBLAS_NUM_THREADS=2 .venv/bin/python docs/speed/probes/blas_threads.py

Prints the median encode ms over the rounds ("none": no product before it).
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
    p.add_argument("--scan", type=int, default=3)
    p.add_argument("--rounds", type=int, default=12)
    args = p.parse_args(argv)
    cloud = KittiSequence(args.root, "00").scan(args.scan)[:, :3].copy()
    reg = Registrar.load("default", sensor=detect_sensor(cloud).geometry, backend="eager")
    reg.adapt_to(reg.lidar)
    cloud = reg.clean(cloud)
    R = np.eye(3, dtype=np.float32)
    ms = {"none": [], "after a product": []}
    for _ in range(args.rounds):
        for kind, v in ms.items():
            if kind != "none":
                cloud @ R.T
            t0 = time.perf_counter()
            reg.encode([cloud])
            v.append((time.perf_counter() - t0) * 1e3)
    print({k: round(float(np.median(v)), 1) for k, v in ms.items()})
    return 0


if __name__ == "__main__":
    sys.exit(main())
