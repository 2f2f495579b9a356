#!/usr/bin/env python3
"""The gap pairs of odometry against the tracked chain between their scans (issue 35).

Runs the odometry as ``regformer run --network every_pair`` does (tracking every scan, every
gap pair through the network lane with the chain as a proposal) and records, for every pair
the network lane answered: the pair result (also when refused), its verdict and reason, the
tracked chain between its two scans (``PairJob.prior``), both covariances, and the reference.
Prints, per gap, the pair's and the chain's errors against the reference (along / across the
true motion), the squared Mahalanobis distance between pair and chain, and how a chain check
would decide; ``--json`` keeps every pair.

    .venv/bin/python benchmarks/chain_check.py --seq .cache/real/hdl32e:00 --gaps 5 10 \\
        --json docs/verification/chain_check_hdl32e.json
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def run(seq, gap: int, weights: str, sensor):
    from regformer_ros.geometry import invert_transform
    from regformer_ros.metrics import is_wrong_pose
    from regformer_ros.odometry.lanes import NetworkLane
    from regformer_ros.odometry.odometry import Odometry
    from regformer_ros.odometry.runner import kitti_frames, run_odometry
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.registrar import Registrar

    reg = Registrar.load(weights, sensor=sensor)
    if sensor is not None:
        reg.adapt_to(sensor)
    pipe = RegistrationPipeline(reg)
    odo = Odometry(pipe, gap=gap)
    rows = []
    inner = odo.apply

    def apply(job, est):
        step = inner(job, est)
        if step is not None:
            rows.append(dict(job=job, est=est, step=step))
        return step

    odo.apply = apply
    rec = run_odometry(odo, kitti_frames(seq), progress=False, lane=NetworkLane(pipe))
    ref = seq.poses_lidar
    index_of = {}
    for k, idx in enumerate(rec.indices):
        index_of[k] = int(idx)
    out = []
    for r in rows:
        job, est, step = r["job"], r["est"], r["step"]
        i, j = index_of[job.target.index], index_of[job.source.index]
        G = invert_transform(ref[i]) @ ref[j]
        # registration frames -> stamps: compare in the frames the pair and chain live in
        from regformer_ros.odometry.odometry import _to_stamp
        left, right = invert_transform(_to_stamp(job.target.scan)), _to_stamp(job.source.scan)
        T = (step.relative_lidar if step.accepted else left @ np.asarray(est.transform) @ right)
        C = left @ np.asarray(job.prior) @ right
        u = G[:3, 3] / max(np.linalg.norm(G[:3, 3]), 1e-9)
        ep, ec = T[:3, 3] - G[:3, 3], C[:3, 3] - G[:3, 3]
        cov = None if est.covariance is None else np.asarray(est.covariance)
        out.append(dict(
            target=i, source=j, accepted=bool(step.accepted), reason=step.reason,
            from_chain=step.from_chain, kind=getattr(est, "kind", ""),
            wrong=is_wrong_pose(T if step.accepted else np.asarray(est.transform), G),
            pipeline_reason=est.reason or "", motion_m=float(np.linalg.norm(G[:3, 3])),
            pair_err_m=float(np.linalg.norm(ep)), pair_along_m=float(ep @ u),
            chain_err_m=float(np.linalg.norm(ec)), chain_along_m=float(ec @ u),
            chain_verified=bool(job.prior_cov is not None and job.source.verified),
            chain_distance=float(step.chain_distance),
            pair_sigma_along_m=(float(np.sqrt(u @ cov[:3, :3] @ u)) if cov is not None
                                else None),
            chain_sigma_along_m=(float(np.sqrt(u @ job.prior_cov[:3, :3] @ u))
                                 if job.prior_cov is not None else None),
            seed=getattr(est, "seed", None), score=float(getattr(est, "score", np.nan))))
    return out


def summary(rows, gap, n_scans=None):
    """Prints the pairs of ``gap`` or more scans (odometry's first scans pair at shorter gaps;
    a pair spans more than ``gap`` scans where tracking refused some between them);
    -> the protocol's counts: RR (published and right, of all pairs), FR (not published
    but the pipeline's estimate right), FA (published and wrong), pairs fused with the
    chain. With ``n_scans``, RR is over every pair of the sequence at that gap: a pair the
    lane was never offered (tracking lost its scan) is a failure too."""
    rows = [r for r in rows if r["source"] - r["target"] >= gap]
    acc = [r for r in rows if r["accepted"]]
    ref_ = [r for r in rows if not r["accepted"]]
    total = max(n_scans - gap, len(rows)) if n_scans else len(rows)
    counts = dict(pairs=total, answered=len(rows),
                  rr=sum(not r["wrong"] for r in acc) / max(total, 1),
                  fr=sum(not r["wrong"] for r in ref_), fa=sum(r["wrong"] for r in acc),
                  from_chain=sum(bool(r["from_chain"]) for r in acc),
                  refused=len(ref_))
    print(f"gap {gap}: " + ", ".join(f"{k} {v:.4f}" if isinstance(v, float) else f"{k} {v}"
                                     for k, v in counts.items()))
    def m(key, rs):
        v = [r[key] for r in rs if r[key] is not None and np.isfinite(r[key])]
        return f"{np.mean(v):+.4f}" if v else "-"
    print(f"  accepted: pair err {m('pair_err_m', acc)} along {m('pair_along_m', acc)}; "
          f"chain err {m('chain_err_m', acc)} along {m('chain_along_m', acc)}; "
          f"pair sigma along {m('pair_sigma_along_m', acc)}, chain {m('chain_sigma_along_m', acc)}")
    d = np.array([r["chain_distance"] for r in acc if np.isfinite(r["chain_distance"])])
    if len(d):
        print(f"  chain distance (accepted): median {np.median(d):.2f}, p90 "
              f"{np.percentile(d, 90):.2f}, max {d.max():.1f}; > 22.46: {(d > 22.46).sum()}")
    for r in ref_:
        print(f"  refused ({r['target']}, {r['source']}): pair err {r['pair_err_m']:.3f} "
              f"chain err {r['chain_err_m']:.3f}: {r['reason'][:110]}")
    return counts


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", required=True, metavar="ROOT:SEQ")
    p.add_argument("--gaps", type=int, nargs="+", default=[5, 10])
    p.add_argument("--weights", default="default")
    p.add_argument("--sensor", default=None, help="a preset (default: the weights')")
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    import torch

    from regformer_ros.data.kitti import KittiSequence
    from regformer_ros.protocol import sensor_preset
    torch.set_num_threads(1)
    root, _, sid = args.seq.rpartition(":")
    seq = KittiSequence(root, sid)
    sensor = sensor_preset(args.sensor) if args.sensor else None
    res = {}
    for g in args.gaps:
        rows = run(seq, g, args.weights, sensor)
        res[str(g)] = {"summary": summary(rows, g, len(seq)), "pairs": rows}
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=0) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
