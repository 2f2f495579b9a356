#!/usr/bin/env python3
"""False accepts and false rejects of the pipeline's verification, on real and simulated pairs.

What is registered (every set for every seed set given with ``--seed-sets``):

- ``true_gapG``: the pairs (i, i + G) of each sequence, for every gap G of ``--gaps``
  (every ``--stride``-th).
- ``adversarial``: wrong hypotheses. From each ``--adv-gap`` true pair (every
  ``--adv-stride``-th) the refiner starts from deliberately wrong transforms alone: the true
  motion shifted along the direction of travel by +-1, 3, 5 m, yawed by +-5, 15, 30 deg,
  mirrored (yawed by 180 deg) and reversed (the inverse motion). A start that GICP brings
  back to the truth is not a wrong hypothesis (counted as "converged"); every other one is,
  and accepting it is a false accept.
- ``unrelated_far``: scans ``--far`` frames apart in one sequence, judged against the
  reference like a true pair (a slow drive may still overlap them: 60 frames of a simulated
  suburb were 11.6 m); usually nothing to register, and accepting a wrong pose is a false
  accept.
- ``unrelated_cross``: scans of two different sequences: nothing to register; accepting is a
  false accept.

A registered pair is *wrong* when it is farther from the reference than
``protocol.WRONG_POSE_M`` / ``WRONG_POSE_DEG``; an accepted wrong pair is a false accept, a
rejected right one a false reject (a rejected wrong one is a true reject: the proposals
failed, and it still counts as a failure in RR). ``>1deg`` counts the accepted right pairs
more than 1 deg from the reference (within what the reference can rule on). Score distributions (structure inlier
fraction, free-space fraction) of right and wrong hypotheses show the margins.

    .venv/bin/python benchmarks/verification_rates.py \\
        --seq .cache/real/kitti_raw:00 --seq .cache/real/hdl32e:00 \\
        --gaps 1 5 10 --stride 3 --seed-sets all identity network --json out.json
"""
from __future__ import annotations

import argparse
import itertools
import json
import sys
import time
from collections import OrderedDict
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from regformer_ros.cli.main import add_pipeline_arguments, load_pipeline  # noqa: E402
from regformer_ros.data.kitti import KittiSequence, read_reference_increments  # noqa: E402
from regformer_ros.metrics import adversarial_starts, is_wrong_pose as is_wrong, rre_deg, rte  # noqa: E402
from regformer_ros.protocol import WRONG_POSE_DEG, WRONG_POSE_M  # noqa: E402
from regformer_ros.registration.pipeline import RegistrationPipeline  # noqa: E402

#: Seed sets: name -> the pipeline's proposal kinds (pairs have no odometry prior).
SEED_SETS = {"all": ("network", "identity"), "identity": ("identity",),
             "network": ("network",)}


def parse_seq(text: str):
    root, sep, seq = text.rpartition(":")
    if not sep or not root or not seq:
        raise argparse.ArgumentTypeError(f"--seq {text!r}: expected ROOT:SEQ")
    return root, seq


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--seq", type=parse_seq, action="append", required=True,
                   help="a KITTI-layout sequence with poses, ROOT:SEQ; repeatable (two or "
                        "more give cross-sequence unrelated pairs)")
    p.add_argument("--gaps", nargs="+", type=int, default=[1, 5, 10], help="true-pair gaps")
    p.add_argument("--stride", type=int, default=3, help="every STRIDE-th true pair")
    p.add_argument("--seed-sets", nargs="+", choices=sorted(SEED_SETS), default=["all"],
                   help="proposal sets to verify (default all)")
    p.add_argument("--adv-gap", type=int, nargs="+", default=[1, 10],
                   help="gaps of the true pairs the wrong starts are built from")
    p.add_argument("--adv-stride", type=int, default=10,
                   help="every N-th true pair gives wrong starts (0 = none)")
    p.add_argument("--far", type=int, default=150, help="frames apart for same-sequence "
                                                       "unrelated pairs (default 150)")
    p.add_argument("--unrelated-stride", type=int, default=15,
                   help="every N-th scan for unrelated pairs (default 15)")
    p.add_argument("--weights", default="default")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, help="write the figures and every row as JSON")
    add_pipeline_arguments(p)
    args = p.parse_args(argv)
    base = load_pipeline(args)
    if base.refiner is None:
        p.error("verification needs --refine gicp")
    pipes = {name: RegistrationPipeline(base.registrar, refine_config=base.refine_config,
                                        seeds=SEED_SETS[name])
             for name in args.seed_sets}
    seqs = OrderedDict((f"{Path(r).name}:{s}", KittiSequence(r, s)) for r, s in args.seq)
    refs = {}
    for (r, s), (name, seq) in zip(args.seq, seqs.items()):
        inc = Path(r) / "reference_increments.txt"
        if inc.is_file():
            refs[name] = read_reference_increments(inc)
        elif not seq.has_ground_truth:
            p.error(f"{name} has no poses: the benchmark needs a reference")

    def reference(s, i, j):
        """T_ij: the chained per-pair reference where the root has one (the shared KITTI
        frames' official poses are 0.12-0.18 m off per frame, ../shared/data/README.md), else
        the sequence's poses."""
        if s not in refs:
            return seqs[s].pair_gt(i, j)
        T = np.eye(4)
        for k in range(i, j):
            T = T @ refs[s][(k, k + 1)]
        return T

    cache: "OrderedDict[tuple, object]" = OrderedDict()

    def scan(s, i):
        key = (s, i)
        if key not in cache:
            cache[key] = base.admit(seqs[s].scan(i))
            while len(cache) > 48:
                cache.popitem(last=False)
        return cache[key]

    rows = []
    t0 = time.time()

    def row_of(kind, seeds, s_a, i, s_b, j, accepted, reason, best, T, gt):
        row = {"kind": kind, "seeds": seeds, "a": f"{s_a}:{i}", "b": f"{s_b}:{j}",
               "accepted": bool(accepted), "reason": reason,
               "seed": best.seed_name if best else "",
               "score": best.structure_inliers if best else 0.0,
               "free_space": best.free_space if best else float("nan"),
               "constraint": best.constraint if best else 0.0,
               "constraint_share": best.constraint_share if best else 0.0,
               "slide_gain": best.slide_gain if best else float("nan")}
        if gt is not None:
            row.update(rte=float(rte(T, gt)), rre=float(rre_deg(T, gt)),
                       wrong=is_wrong(T, gt))
        else:
            row["wrong"] = True
        rows.append(row)
        return row

    def pair(kind, s_a, i, s_b, j, gt=None):
        for name, pipe in pipes.items():
            est = pipe.register(scan(s_b, j), scan(s_a, i))
            row_of(kind, name, s_a, i, s_b, j, est.accepted, est.reason,
                   est.refine.best if est.refine else None, est.transform, gt)

    def adversarial(s, i, j, gt):
        src, tgt = scan(s, j), scan(s, i)
        base.preprocess(src)
        base.preprocess(tgt)
        for name, T0 in adversarial_starts(gt):
            res = base.refiner.refine(src.geometry, tgt.geometry, [(name, T0)])
            row_of("adversarial", name, s, i, s, j, res.accepted, res.reason, res.best,
                   res.transform, gt)

    todo = []
    for s, seq in seqs.items():
        for gap in args.gaps:
            todo += [("true", s, i, i + gap, gap) for i in range(0, len(seq) - gap,
                                                                 args.stride)]
        if args.adv_stride > 0:
            for gap in args.adv_gap:
                todo += [("adv", s, i, i + gap, gap) for i in range(0, len(seq) - gap,
                                                                    args.adv_stride)]
        todo += [("far", s, i, i + args.far, 0) for i in
                 range(0, len(seq) - args.far, args.unrelated_stride)]
    for (sa, a), (sb, b) in itertools.combinations(seqs.items(), 2):
        todo += [("cross", sa, i, sb, i) for i in range(0, min(len(a), len(b)),
                                                        args.unrelated_stride)]
    for n, job in enumerate(todo, 1):
        what, s = job[0], job[1]
        if what == "true":
            _, _, i, j, gap = job
            pair(f"true_gap{gap}", s, i, s, j, reference(s, i, j))
        elif what == "adv":
            _, _, i, j, gap = job
            adversarial(s, i, j, reference(s, i, j))
        elif what == "far":
            _, _, i, j, _ = job
            pair("unrelated_far", s, i, s, j, reference(s, i, j))
        else:
            _, sa, i, sb, j = job
            pair("unrelated_cross", sa, i, sb, j)
        if n % 10 == 0 or n == len(todo):
            print(f"\r[{n}/{len(todo)}] {time.time() - t0:.0f} s", end="", file=sys.stderr,
                  flush=True)
    print(file=sys.stderr)

    out = {"seqs": list(seqs), "pipeline": base.describe(), "wall_s": time.time() - t0,
           "wrong_pose": [WRONG_POSE_M, WRONG_POSE_DEG], "summary": summarize(rows)}
    print(f"pipeline: {base.describe()}")
    print(f"wrong = farther than {WRONG_POSE_M:g} m or {WRONG_POSE_DEG:g} deg from the reference")
    print_summary(out["summary"])
    if args.json:
        Path(args.json).write_text(json.dumps({**out, "rows": rows}, indent=1))
        print(f"wrote {args.json}")
    return 0


def summarize(rows):
    """Per (sequence, kind, seed set): counts and score quantiles of right / wrong hypotheses."""
    groups = OrderedDict()
    for r in rows:
        seq = r["a"].rsplit(":", 1)[0] if r["kind"] != "unrelated_cross" else "cross"
        seeds = "adversarial" if r["kind"] == "adversarial" else r["seeds"]
        groups.setdefault((seq, r["kind"], seeds), []).append(r)
    out = []
    for (seq, kind, seeds), rs in groups.items():
        right = [r for r in rs if not r["wrong"]]
        wrong = [r for r in rs if r["wrong"]]
        g = {"seq": seq, "kind": kind, "seeds": seeds, "pairs": len(rs),
             "accepted": sum(r["accepted"] for r in rs),
             "false_accepts": sum(r["accepted"] for r in wrong),
             "false_rejects": sum(not r["accepted"] for r in right),
             "true_rejects": sum(not r["accepted"] for r in wrong),
             "right": len(right), "wrong": len(wrong),
             "accepted_over_1deg": sum(r["accepted"] and r["rre"] > 1.0 for r in right)}
        for name, sub in (("right", right), ("wrong", wrong)):
            for key in ("score", "free_space"):
                v = np.array([r[key] for r in sub], dtype=np.float64)
                v = v[np.isfinite(v)]
                if len(v):
                    g[f"{name}_{key}"] = [float(np.min(v)), float(np.percentile(v, 5)),
                                          float(np.median(v)), float(np.percentile(v, 95)),
                                          float(np.max(v))]
        out.append(g)
    return out


def print_summary(summary):
    print(f"{'sequence':>14} {'kind':>16} {'seeds':>11} {'pairs':>5} {'acc':>4} {'right':>5} "
          f"{'FA':>3} {'FR':>3} {'FR %':>6} {'TRej':>4} {'>1deg':>5}   right: inliers min/p5, free p95/max"
          f" | wrong: inliers p95/max, free min/p5")
    for g in summary:
        fr = 100.0 * g["false_rejects"] / g["right"] if g["right"] else float("nan")
        rs, rf = g.get("right_score"), g.get("right_free_space")
        ws, wf = g.get("wrong_score"), g.get("wrong_free_space")
        a = (f"{rs[0]:.2f}/{rs[1]:.2f}" if rs else "-") + ", " + \
            (f"{rf[3]:.3f}/{rf[4]:.3f}" if rf else "-")
        b = (f"{ws[3]:.2f}/{ws[4]:.2f}" if ws else "-") + ", " + \
            (f"{wf[0]:.3f}/{wf[1]:.3f}" if wf else "-")
        print(f"{g['seq']:>14} {g['kind']:>16} {g['seeds']:>11} {g['pairs']:>5} "
              f"{g['accepted']:>4} {g['right']:>5} {g['false_accepts']:>3} "
              f"{g['false_rejects']:>3} {fr:>6.1f} {g['true_rejects']:>4} "
              f"{g['accepted_over_1deg']:>5}   {a} | {b}")


if __name__ == "__main__":
    sys.exit(main())
