#!/usr/bin/env python3
"""A tilted LiDAR mount: does a pitched sensor register as well as a level one?

One simulated town is driven twice with the same seed: once with a level sensor, once with
the sensor pitched by ``--pitch`` degrees on the vehicle (``SimConfig.mount_pitch_deg``: the
beams themselves are tilted, as on a real tilted mount). Both runs go through odometry with
the mount as the extrinsic (LiDAR -> base); the tilted one twice: levelled first (the default:
the mount rotation is applied before the structure test, the crop and the projection) and in
the LiDAR frame as given (``Odometry(level=False)``, the behaviour before). Each relative
base motion published is compared with the truth: RR (rejected pairs are failures), median
RTE / RRE, rejections; the network alone (its level-0 estimate, conjugated the same way) too.

    .venv/bin/python docs/sensors/probes/tilted_mount.py --seed 8010 --frames 40 --pitch 10 --gap 1 5
"""
import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(next(p for p in Path(__file__).resolve().parents if (p / "package.xml").is_file())))

from regformer_ros.cli.main import add_pipeline_arguments, load_pipeline  # noqa: E402
from regformer_ros.data.simulate import SimConfig, Simulator  # noqa: E402
from regformer_ros.geometry import euler_to_matrix, invert_transform  # noqa: E402
from regformer_ros.metrics import registration_summary  # noqa: E402
from regformer_ros.odometry.odometry import Odometry  # noqa: E402
from regformer_ros.protocol import sensor_preset  # noqa: E402


def run(pipe, sim, E, gap, level):
    """-> (pipeline relative poses, their truth, network relative poses, their truth)."""
    odo = Odometry(pipe, gap=gap, extrinsic=E, level=level)
    E_inv = invert_transform(E)
    gt_base = E @ sim.poses_lidar @ E_inv
    est, gt, net, gt_net = [], [], [], []
    targets = {}
    for i in range(len(sim)):
        step = odo.process(sim.scan(i), int(i * 1e8), "lidar")
        j = step.target_index
        if step.accepted:
            targets[step.index] = i
        truth = None
        if j is not None and j in targets:
            truth = invert_transform(gt_base[targets[j]]) @ gt_base[i]
        if truth is None:
            continue
        est.append(step.relative if step.relative is not None else np.full((4, 4), np.nan))
        gt.append(truth)
        if step.estimate is not None and getattr(step.estimate, "levels", None) is not None:
            Ev = odo.extrinsic
            net_T = step.estimate.levels[-1]
            net.append(Ev @ net_T @ invert_transform(Ev))
            gt_net.append(truth)
    return np.array(est), np.array(gt), np.array(net), np.array(gt_net)


def line(name, rel, gt):
    ok = np.isfinite(rel).all(axis=(1, 2))
    s = registration_summary(np.where(ok[:, None, None], rel, np.eye(4) * 1e3), gt)
    d = [invert_transform(g) @ r for r, g in zip(rel[ok], gt[ok])]
    te = [np.linalg.norm(x[:3, 3]) for x in d]
    re = [np.degrees(np.arccos(np.clip((np.trace(x[:3, :3]) - 1) / 2, -1, 1))) for x in d]
    print(f"  {name:32s} RR {100 * s['rr']:6.2f} % ({s['successes']}/{len(gt)}), rejected "
          f"{int((~ok).sum())}, median RTE {np.median(te) if te else float('nan'):.3f} m, "
          f"RRE {np.median(re) if re else float('nan'):.3f} deg", flush=True)


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=8010)
    p.add_argument("--frames", type=int, default=40)
    p.add_argument("--pitch", type=float, default=10.0, help="mount pitch, degrees (<= 10)")
    p.add_argument("--sim-sensor", default="kitti", help="simulated sensor preset")
    p.add_argument("--scene", default="street")
    p.add_argument("--gap", type=int, nargs="+", default=[1, 5])
    p.add_argument("--weights", default="default")
    p.add_argument("--device", default="cpu")
    add_pipeline_arguments(p)
    args = p.parse_args()
    sensor = sensor_preset(args.sim_sensor)
    for pitch in (0.0, args.pitch):
        sim = Simulator(SimConfig(seed=args.seed, frames=args.frames, sensor=sensor,
                                  scene=args.scene, mount_pitch_deg=pitch))
        E = np.eye(4)
        E[:3, :3] = euler_to_matrix(0.0, np.radians(pitch), 0.0)
        E[:3, 3] = (0.0, 0.0, 1.7)
        for level in ((True,) if pitch == 0 else (True, False)):
            for gap in args.gap:
                args.sensor = args.sim_sensor
                pipe = load_pipeline(args, sensor=sensor)
                if pitch:
                    pipe.registrar.adapt_to(sensor, E[:3, :3] if level else None)
                est, gt, net, gt_net = run(pipe, sim, E, gap, level)
                what = ("level sensor" if pitch == 0 else
                        f"pitch {pitch:g} deg, " + ("levelled" if level else "as given"))
                print(f"{what}, gap {gap}:")
                line("pipeline", est, gt)
                if len(net):
                    line("network alone", net, gt_net)


if __name__ == "__main__":
    main()
