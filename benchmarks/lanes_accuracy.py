#!/usr/bin/env python3
"""Accuracy of what the node publishes, deterministic (every pair through the network lane):
the tracked trajectory's ATE (gap 1) and the published gap pairs' RR, RTE, RRE and false
accepts at gaps 1, 5 and 10, per sequence. One JSON row per sequence and gap.

It also runs the code of before issue 33 (the serial pipeline, whose odometry published the
pairs at the gap), so that both sides come from one script: check out the old commit in a
worktree and put it first on the path,

    git worktree add /tmp/before 341126a
    PYTHONPATH=/tmp/before .venv/bin/python benchmarks/lanes_accuracy.py --tag before \\
        --json docs/speed/lanes/accuracy/before.json --seq .cache/real/kitti_raw:00 ...
    .venv/bin/python benchmarks/lanes_accuracy.py --tag after \\
        --json docs/speed/lanes/accuracy/after.json --seq .cache/real/kitti_raw:00 ...

A false accept is a published pair farther than ``protocol.WRONG_POSE_M`` / ``_DEG`` from the
reference; RR counts every pair, a pair not published being a failure.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path


def rows(seq, spec: str, tag: str, reg, gaps):
    import numpy as np

    from regformer_ros.geometry import invert_transform
    from regformer_ros.metrics import ate_rmse, rre_deg, rte
    from regformer_ros.odometry.odometry import Odometry
    from regformer_ros.odometry.runner import kitti_frames, run_odometry
    from regformer_ros.protocol import WRONG_POSE_DEG, WRONG_POSE_M
    from regformer_ros.registration.pipeline import RegistrationPipeline

    for gap in gaps:
        pipe = RegistrationPipeline(reg)
        odo = Odometry(pipe, gap=gap)
        if hasattr(odo, "apply"):            # the two lanes (issue 33 on)
            from regformer_ros.odometry.lanes import NetworkLane
            rec = run_odometry(odo, kitti_frames(seq), progress=False, lane=NetworkLane(pipe))
        else:                                 # the serial pipeline: its pairs are the odometry's
            rec = run_odometry(odo, kitti_frames(seq), progress=False)
        gt = seq.poses_lidar[rec.indices]
        gt = invert_transform(gt[0]) @ gt
        by = dict(zip(rec.indices.tolist(), gt))
        e = []
        for (i, j), T, ok in zip(rec.pairs, rec.rel_est, rec.accepted):
            Tg = invert_transform(by[i]) @ by[j]
            e.append((float(ok), float(rte(T, Tg)) if ok else np.nan,
                      float(rre_deg(T, Tg)) if ok else np.nan))
        e = np.array(e, dtype=float).reshape(-1, 3)
        ok = e[:, 0] > 0
        succ = ok & (e[:, 1] < 2.0) & (e[:, 2] < 5.0)
        yield {"version": tag, "seq": spec, "gap": gap, "pairs": int(len(e)),
               "published": int(ok.sum()), "rr": float(succ.mean()) if len(e) else None,
               "rte_mean_m": float(np.nanmean(e[succ, 1])) if succ.any() else None,
               "rre_mean_deg": float(np.nanmean(e[succ, 2])) if succ.any() else None,
               "false_accepts": int((ok & ((e[:, 1] > WRONG_POSE_M)
                                           | (e[:, 2] > WRONG_POSE_DEG))).sum()),
               "ate_m": float(ate_rmse(gt, rec.poses)) if gap == 1 else None}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--seq", action="append", required=True, metavar="ROOT:SEQ",
                   help="KITTI-layout sequence with poses; repeatable")
    p.add_argument("--gaps", type=int, nargs="+", default=[1, 5, 10])
    p.add_argument("--tag", default="after", help="the version's name in the rows")
    p.add_argument("--weights", default="default")
    p.add_argument("--json", required=True)
    args = p.parse_args(argv)
    from regformer_ros import blas  # noqa: F401
    from regformer_ros.data.kitti import KittiSequence
    from regformer_ros.registration.registrar import Registrar

    reg = Registrar.load(args.weights)
    out = []
    for spec in args.seq:
        root, _, s = spec.rpartition(":")
        for row in rows(KittiSequence(root, s), spec, args.tag, reg, args.gaps):
            out.append(row)
            print(json.dumps(row), flush=True)
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
