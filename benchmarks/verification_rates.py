#!/usr/bin/env python3
"""False-accept and false-reject rates of the pipeline's verification.

True pairs: (i, i + gap) of each sequence, for every gap given. Unrelated pairs: scans of one
sequence more than ``--far`` frames apart, and scans of two different sequences (different
towns / drives). A true pair is falsely rejected when the pipeline rejects it; an unrelated
pair is falsely accepted when the pipeline accepts it. Also prints the score distributions
(structure inlier fraction of the selected hypothesis) so the margin to the threshold shows.

    .venv/bin/python benchmarks/verification_rates.py --kitti .cache/sim_heldout \\
        --seqs 00 01 02 --gaps 1 10 --stride 5 --json verification.json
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
from regformer_ros.data.kitti import KittiSequence  # noqa: E402
from regformer_ros.metrics import rre_deg, rte  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--kitti", required=True, help="KITTI-layout root")
    p.add_argument("--seqs", nargs="+", required=True, help="sequences (>= 2 for cross pairs)")
    p.add_argument("--gaps", nargs="+", type=int, default=[1, 10], help="true-pair gaps")
    p.add_argument("--stride", type=int, default=5, help="every STRIDE-th true pair")
    p.add_argument("--far", type=int, default=150, help="frames apart for same-sequence "
                                                       "unrelated pairs (default 150)")
    p.add_argument("--unrelated-stride", type=int, default=15,
                   help="every N-th scan for unrelated pairs (default 15)")
    p.add_argument("--weights", default="default")
    p.add_argument("--device", default="cpu")
    p.add_argument("--json", default=None, help="write the figures as JSON")
    add_pipeline_arguments(p)
    args = p.parse_args(argv)
    pipe = load_pipeline(args)
    seqs = OrderedDict((s, KittiSequence(args.kitti, s)) for s in args.seqs)

    cache: "OrderedDict[tuple, object]" = OrderedDict()

    def scan(s, i):
        key = (s, i)
        if key not in cache:
            cache[key] = pipe.admit(seqs[s].scan(i))
            while len(cache) > 64:
                cache.popitem(last=False)
        return cache[key]

    rows = []
    t0 = time.time()

    def do(kind, s_a, i, s_b, j, gt=None):
        est = pipe.register(scan(s_b, j), scan(s_a, i))
        row = {"kind": kind, "a": f"{s_a}:{i}", "b": f"{s_b}:{j}", "accepted": est.accepted,
               "score": est.score, "reason": est.reason, "seed": est.seed}
        if gt is not None:
            row["rte"] = float(rte(est.transform, gt))
            row["rre"] = float(rre_deg(est.transform, gt))
        rows.append(row)

    for s, seq in seqs.items():
        for gap in args.gaps:
            for i in range(0, len(seq) - gap, args.stride):
                do(f"true_gap{gap}", s, i, s, i + gap, seq.pair_gt(i, i + gap))
        for i in range(0, len(seq) - args.far, args.unrelated_stride):
            do("unrelated_far", s, i, s, i + args.far)
    for (sa, a), (sb, b) in itertools.combinations(seqs.items(), 2):
        for i in range(0, min(len(a), len(b)), args.unrelated_stride):
            do("unrelated_cross", sa, i, sb, i)

    out = {"root": args.kitti, "seqs": args.seqs, "pipeline": pipe.describe(),
           "wall_s": time.time() - t0, "kinds": {}}
    print(f"pipeline: {pipe.describe()}")
    print(f"{'kind':>18} {'pairs':>6} {'accepted':>9} {'rate':>8} {'score min':>10} "
          f"{'p5':>6} {'median':>7} {'max':>6}   notes")
    for kind in sorted({r["kind"] for r in rows}):
        rs = [r for r in rows if r["kind"] == kind]
        acc = sum(r["accepted"] for r in rs)
        sc = np.array([r["score"] for r in rs], dtype=np.float64)
        true = kind.startswith("true")
        rate = (len(rs) - acc) / len(rs) if true else acc / len(rs)
        name = "false-reject" if true else "false-accept"
        note = ""
        if true:
            bad = [r for r in rs if r["accepted"] and (r["rte"] > 2.0 or r["rre"] > 5.0)]
            note = f"accepted but wrong (RTE > 2 m or RRE > 5 deg): {len(bad)}"
        print(f"{kind:>18} {len(rs):>6} {acc:>9} {100 * rate:>7.2f}% {sc.min():>10.3f} "
              f"{np.percentile(sc, 5):>6.3f} {np.median(sc):>7.3f} {sc.max():>6.3f}   "
              f"{name}; {note}")
        out["kinds"][kind] = {"pairs": len(rs), "accepted": int(acc), name: rate,
                              "score_min": float(sc.min()), "score_p5": float(np.percentile(sc, 5)),
                              "score_median": float(np.median(sc)),
                              "score_max": float(sc.max())}
    if args.json:
        Path(args.json).write_text(json.dumps({**out, "rows": rows}, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
