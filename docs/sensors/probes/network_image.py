#!/usr/bin/env python3
"""Which image should the network see of a sensor it was not trained for? The network alone
(shipped weights, eager, no GICP) on real pairs, with the projection geometry as a variant:

  trained   the weights' own image (64 x 1792 over KITTI's +2 .. -24.8 deg: a wider sensor's
            channels outside it are dropped)
  resample  the trained size over the sensor's own FOV (protocol.network_geometry: the default)
  native    one row per channel (the sensor's own geometry: does not fit the trained windows
            for fewer than 64 rows, reported as such)

    .venv/bin/python docs/sensors/probes/network_image.py --seq .cache/real/hdl32e:00 --gap 5 --stride 2 \\
        --sensor hdl32e
"""
import argparse
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(next(p for p in Path(__file__).resolve().parents if (p / "package.xml").is_file())))

from regformer_ros.data.kitti import KittiSequence  # noqa: E402
from regformer_ros.geometry import invert_transform, rotation_angle_deg  # noqa: E402
from regformer_ros.model.regformer import RegFormer  # noqa: E402
from regformer_ros.protocol import (RRE_THRESHOLD_DEG, RTE_THRESHOLD_M, SENSOR_PRESETS,  # noqa: E402
                                    network_geometry)
from regformer_ros.registration.registrar import (DEFAULT_WEIGHTS, Registrar,  # noqa: E402
                                                  WeightsError, build_model, read_weights)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", required=True, metavar="ROOT:SEQ")
    p.add_argument("--gap", type=int, default=5)
    p.add_argument("--stride", type=int, default=1)
    p.add_argument("--sensor", required=True, choices=sorted(SENSOR_PRESETS))
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    root, _, seq_id = args.seq.rpartition(":")
    seq = KittiSequence(root, seq_id)
    pairs = [(i, i + args.gap) for i in range(0, len(seq) - args.gap, args.stride)]
    blob = read_weights(DEFAULT_WEIGHTS)
    trained = build_model(blob).cfg.sensor
    lidar = SENSOR_PRESETS[args.sensor]
    variants = {"trained": trained, "resample": network_geometry(lidar, trained),
                "native": lidar}
    print(f"{args.seq} gap {args.gap} stride {args.stride}: {len(pairs)} pairs, sensor "
          f"{args.sensor}; network alone, RR = RTE < {RTE_THRESHOLD_M} m and RRE < "
          f"{RRE_THRESHOLD_DEG} deg")
    for name, geometry in variants.items():
        cfg = build_model(blob).cfg
        try:
            from dataclasses import replace
            model = RegFormer(replace(cfg, sensor=geometry))
            model.load_state_dict(blob["model"])
        except (ValueError, RuntimeError, WeightsError) as exc:
            print(f"  {name:9s} {geometry.height} x {geometry.width}: does not fit the weights "
                  f"({str(exc).splitlines()[0][:90]})")
            continue
        reg = Registrar(model, "cpu")
        te, re_ = [], []
        for i, j in pairs:
            D = invert_transform(seq.pair_gt(i, j)) @ reg.register(seq.scan(j), seq.scan(i)).transform
            te.append(np.linalg.norm(D[:3, 3]))
            re_.append(rotation_angle_deg(D[:3, :3]))
            reg.clear_cache()
        te, re_ = np.array(te), np.array(re_)
        ok = (te < RTE_THRESHOLD_M) & (re_ < RRE_THRESHOLD_DEG)
        print(f"  {name:9s} {geometry.height} x {geometry.width} over {geometry.fov_up_deg:+.2f} "
              f"to {geometry.fov_down_deg:+.2f} deg: RR {100 * ok.mean():5.1f} %, median RTE "
              f"{np.median(te):.3f} m, median RRE {np.median(re_):.2f} deg", flush=True)


if __name__ == "__main__":
    main()
