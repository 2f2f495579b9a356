#!/usr/bin/env python3
"""The network's direction prior: its error on the six real KITTI pairs when both scans of
each pair are turned by a common yaw (the motion then points that way in the LiDAR frame;
the reference is conjugated, Rz T Rz^-1). The network sees the scans as they come
(heading 0).

    .venv/bin/python docs/adaptation/probes/heading_prior.py regformer_ros/weights/regformer_synthetic.pt \\
        [MORE_WEIGHTS ...] [--yaws 0 45 90 124 180 270]

Prints, per weight file, the mean RTE (m) of the network alone over the five pairs at each yaw.
"""
import argparse
import sys
from pathlib import Path

import numpy as np

HERE = next(p for p in Path(__file__).resolve().parents if (p / "package.xml").is_file())
sys.path.insert(0, str(HERE))

from regformer_ros.data.kitti import KittiSequence, read_reference_increments  # noqa: E402
from regformer_ros.geometry import yaw_transform  # noqa: E402
from regformer_ros.registration.registrar import Registrar  # noqa: E402
from regformer_ros.sensors import sensor_from_options  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("weights", nargs="+")
    p.add_argument("--root", default=str(HERE.parent / "shared" / "data" / "kitti00_frames0-5"))
    p.add_argument("--yaws", type=float, nargs="+", default=[0, 45, 90, 124, 180, 270])
    args = p.parse_args(argv)
    seq = KittiSequence(args.root, "00")
    ref = read_reference_increments(Path(args.root) / "reference_increments.txt")
    scans = [seq.scan(i) for i in range(len(seq))]
    print("weights".ljust(60) + "".join(f"{y:>9g}" for y in args.yaws))
    for w in args.weights:
        reg = Registrar.load(w, sensor=sensor_from_options("kitti"), backend="eager")
        reg.adapt_to(reg.lidar)
        row = []
        for yaw in args.yaws:
            M = yaw_transform(yaw)
            turned = [np.c_[s[:, :3] @ M[:3, :3].T, s[:, 3:]].astype(np.float32) for s in scans]
            err = [np.linalg.norm(reg.register(turned[i], turned[i - 1]).transform[:3, 3]
                                  - (M @ ref[(i - 1, i)] @ M.T)[:3, 3])
                   for i in range(1, len(scans))]
            row.append(float(np.mean(err)))
        print(str(w)[-60:].ljust(60) + "".join(f"{e:>9.3f}" for e in row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
