#!/usr/bin/env python3
"""Consistency of the published covariances: NEES per axis, and the calibration factor.

For every verified pair (i, i + gap) of each sequence the error of the pipeline's relative
pose against the reference, e = (dp, dtheta) with ``T = perturb(T_ref, e)`` (the covariance's
own convention: target frame, ROS order), is compared with the published covariance C:
NEES per axis is the mean of e_k^2 / C_kk over the pairs (1 = consistent; above 1 the
covariance is optimistic, below 1 conservative). The factor that would make an axis
consistent is ``covariance_scale * NEES``; the script prints it per axis and the largest.

The "pairs" rows are the network lane's pair estimates with the Hessian covariance and the
odometry's relative floor (``DEFAULT_RELATIVE_FLOOR``): the relative poses the node
publishes (factor: ``covariance_scale``). The tracking lane (``regformer run``'s loop, the
node's odometry) is checked the same way: "tracking step", each verified scan's map-aligned
motion from the last verified scan over its covariance (the VGICP Hessian's, factor:
``track_covariance_scale``); "odometry", at every scan the accumulated pose's error against
the reference pose over the published pose covariance.

Reference quality matters: on real drives the references are registration chains (1.7-17 cm
agreement, ``../shared/data/README.md``), so there the NEES also holds the reference's own
error; simulated towns have exact truth. ``benchmarks/anchored_reference.py`` writes a
reference that hardly drifts (every scan registered to an anchor scan) for the odometry rows
(``--ref-model anchored``).

    .venv/bin/python benchmarks/covariance_calibration.py \\
        --seq .cache/sim_test21:00 --seq .cache/real/kitti_raw:00 --gaps 1 10 --stride 2
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regformer_ros.cli.main import add_pipeline_arguments, load_pipeline  # noqa: E402
from regformer_ros.data.kitti import KittiSequence  # noqa: E402
from regformer_ros.geometry import (floor_covariance, invert_transform,  # noqa: E402
                                    pose_difference)
from regformer_ros.metrics import nees  # noqa: E402
from regformer_ros.odometry.odometry import DEFAULT_RELATIVE_FLOOR, Odometry  # noqa: E402

AXES = ("x", "y", "z", "rotX", "rotY", "rotZ")


def pair_nees(pipe, seq: KittiSequence, gap: int, stride: int):
    """(errors (N, 6), covariances (N, 6, 6)) of the verified pairs at this gap."""
    errs, covs = [], []
    cache = {}

    def scan(i):
        if i not in cache:
            cache[i] = pipe.admit(seq.scan(i))
            for k in [k for k in cache if k < i - gap]:
                del cache[k]
        return cache[i]

    for i in range(0, len(seq) - gap, stride):
        est = pipe.register(scan(i + gap), scan(i))
        if est.accepted and est.covariance is not None:
            errs.append(pose_difference(est.transform, seq.pair_gt(i, i + gap)))
            # what the node publishes: the Hessian covariance with the relative floor
            covs.append(floor_covariance(est.covariance, DEFAULT_RELATIVE_FLOOR))
    return np.array(errs).reshape(-1, 6), np.array(covs).reshape(-1, 6, 6)


def odometry_nees(pipe, seq: KittiSequence, ref_var=None, chained: bool = True):
    """(errors, covariances) of the accumulated odometry pose at every verified scan, and
    (errors, covariances) of the tracking step of every verified scan (``regformer run``'s
    tracking lane: the map-aligned motion from the last verified scan, with its covariance).

    ``ref_var`` (6,): the reference's own variance, added to the covariance here. With
    ``chained`` it is per pair: a reference that is itself a registration chain drifts like a
    random walk, so at scan k its pose carries k times it (the two references of the HDL-32E
    drive disagree by 5.0 / 17.4 cm at gaps 1 / 10, about sqrt(10) apart). Without, it is
    per pose: an anchored reference (``benchmarks/anchored_reference.py``) does not drift."""
    odo = Odometry(pipe, gap=1)
    P0 = seq.poses_lidar[0]
    errs, covs, rel_errs, rel_covs = [], [], [], []
    for i in range(len(seq)):
        step = odo.process(seq.scan(i), int(round(seq.times[i] * 1e9)) + 1, "lidar")
        if i == 0 or not step.accepted:
            continue
        errs.append(pose_difference(step.pose_lidar, invert_transform(P0) @ seq.poses_lidar[i]))
        k = i if chained else 1
        covs.append(step.pose_cov + (0.0 if ref_var is None else k * np.diag(ref_var)))
        # the tracking step and its covariance
        rel_errs.append(pose_difference(step.relative_lidar,
                                        seq.pair_gt(step.target_index, step.index)))
        rel_covs.append(step.relative_cov)
    shape = lambda a, *s: np.array(a).reshape(-1, *s)  # noqa: E731
    return (shape(errs, 6), shape(covs, 6, 6)), (shape(rel_errs, 6), shape(rel_covs, 6, 6))


def rows(pipe, seq: KittiSequence, args, ref_var):
    """(what, errors (N, 6), covariances (N, 6, 6)) of each row of one sequence, in turn:
    the pairs at each of ``args.gaps``, then (unless ``args.no_odometry``) the odometry pose
    and the tracking step, from one odometry run."""
    for g in args.gaps:
        yield (f"pairs gap {g}", *pair_nees(pipe, seq, g, args.stride))
    if not args.no_odometry:
        odo, rel = odometry_nees(pipe, seq, ref_var, args.ref_model == "chain")
        yield ("odometry", *odo)
        yield ("tracking step", *rel)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--seq", action="append", required=True,
                   help="KITTI-layout sequence with poses, ROOT:SEQ; repeatable")
    p.add_argument("--gaps", type=int, nargs="+", default=[1, 10])
    p.add_argument("--stride", type=int, default=2)
    p.add_argument("--no-odometry", action="store_true", help="pairs only")
    p.add_argument("--ref-sigma", nargs=2, type=float, action="append", default=None,
                   metavar=("M", "DEG"),
                   help="the reference's own per-pair sigma (translation m, rotation deg), "
                        "added to every pair variance, and k times to the odometry's at scan k "
                        "(a chained reference drifts as a random walk); one per --seq, in "
                        "order (default 0: exact truth, as in simulated towns)")
    p.add_argument("--ref-model", choices=("chain", "anchored"), default="chain",
                   help="chain (default): --ref-sigma is per pair, the odometry gets k times "
                        "it at scan k; anchored: per pose (a reference written by "
                        "anchored_reference.py), the odometry gets it once and a pair twice")
    p.add_argument("--weights", default="default")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None)
    add_pipeline_arguments(p)
    args = p.parse_args(argv)
    pipe = load_pipeline(args)
    cfg = pipe.refine_config
    scales = {"pairs": cfg.covariance_scale, "tracking step": cfg.track_covariance_scale}
    out = {"covariance_scale": cfg.covariance_scale,
           "track_covariance_scale": cfg.track_covariance_scale, "rows": []}
    print(f"covariance_scale {cfg.covariance_scale:g}, track_covariance_scale "
          f"{cfg.track_covariance_scale:g}; NEES per axis ({' '.join(AXES)}); 1 = consistent")
    if args.ref_sigma is not None and len(args.ref_sigma) != len(args.seq):
        p.error("give --ref-sigma once per --seq")
    for k, spec in enumerate(args.seq):
        ref_var = None
        if args.ref_sigma is not None:
            m, deg = args.ref_sigma[k]
            ref_var = [m * m] * 3 + [np.radians(deg) ** 2] * 3
        pair_ref_var = ref_var
        if ref_var is not None and args.ref_model == "anchored":
            pair_ref_var = [2.0 * v for v in ref_var]     # two poses' errors
        root, _, s = spec.rpartition(":")
        seq = KittiSequence(root, s)
        name = f"{Path(root).name}:{s}"
        for what, e, c in rows(pipe, seq, args, ref_var):
            if not len(e):
                print(f"{name:>16} {what:>12}: no verified pair")
                continue
            v = nees(e, c, pair_ref_var if what != "odometry" else None)  # odometry: above
            scale = scales.get(what.split(" gap")[0], float("nan"))
            row = {"seq": name, "what": what, "n": len(e), "nees": v.tolist(),
                   "ref_var": ref_var, "ref_model": args.ref_model,
                   "rms_error": np.sqrt(np.mean(e ** 2, axis=0)).tolist(),
                   "factor_for_nees_1": (scale * v).tolist()}
            out["rows"].append(row)
            print(f"{name:>16} {what:>12} n={len(e):>4}  NEES " +
                  " ".join(f"{x:6.2f}" for x in v) +
                  f"   max {v.max():6.2f}  (factor for max-axis NEES 1: {scale * v.max():7.1f})")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
