"""``regformer demo``: register a synthetic full-resolution pair and print the estimate.

(The ROS end-to-end demo replaces this once the node lands.)
"""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", default="default", help="weight file (default: shipped weights)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or auto")


def run(args) -> int:
    import numpy as np

    from ..geometry import euler_to_matrix
    from ..metrics import rre_deg, rte
    from ..registrar import Registrar
    from .bench import synthetic_scan

    reg = Registrar.load(args.weights, device=args.device)
    tgt = synthetic_scan(120_000, reg.sensor, 0)
    T = np.eye(4)
    T[:3, :3] = euler_to_matrix(0.0, 0.0, 0.05)
    T[:3, 3] = (1.0, 0.1, 0.0)
    src = ((tgt - T[:3, 3]) @ T[:3, :3]).astype(np.float32)
    res = reg.register(src, tgt)
    print(f"weights: {reg.weights_path or 'UNTRAINED network (no shipped weights yet): the pose is noise'}")
    np.set_printoptions(precision=4, suppress=True)
    print("ground truth T_ts:\n", T)
    print("estimate T_ts:\n", res.transform)
    print(f"RTE {rte(res.transform, T):.3f} m  RRE {rre_deg(res.transform, T):.3f} deg  "
          f"({res.elapsed_ms:.1f} ms, {res.n_source} / {res.n_target} points)")
    return 0
