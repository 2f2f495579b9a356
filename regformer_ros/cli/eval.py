"""``regformer eval``: the paper's pair-registration protocol (DGR / HRegNet, spec section 8).

For each sequence: pairs (i, i + gap), RR with RTE < 2 m and RRE < 5 deg, RTE / RRE mean and
std over successful pairs, ms per pair; per level (3 = BAT + head only, 0 = fully refined);
a table per sequence and overall, a JSON file, the RR-curve plot, and optionally every pair's
estimate and ground truth (``--save-pairs``) so the numbers can be recomputed independently.
"""
from __future__ import annotations

import argparse
import json
import math
from collections import OrderedDict
from pathlib import Path

from .. import protocol
from .main import CliError, load_registrar

LEVEL_NAMES = ("3", "2", "1", "0")


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kitti", required=True, metavar="ROOT", help="KITTI-layout dataset root")
    p.add_argument("--seqs", nargs="+", default=list(protocol.KITTI_TEST_SEQS),
                   help=f"sequences to evaluate (default: {' '.join(protocol.KITTI_TEST_SEQS)})")
    p.add_argument("--gap", type=int, default=protocol.PAPER_GAP,
                   help=f"pair gap: target i, source i + gap (default {protocol.PAPER_GAP})")
    p.add_argument("--stride", type=int, default=1, help="use every STRIDE-th pair (default 1)")
    p.add_argument("--max-pairs", type=int, default=None, help="at most this many pairs per sequence")
    p.add_argument("--weights", default="default", help="weight file (default: shipped weights)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
    p.add_argument("--batch", type=int, default=1, help="pairs per forward pass (default 1)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", default="eval_out", help="output folder (default eval_out/)")
    p.add_argument("--json", default=None, help="JSON results file (default OUT/eval.json)")
    p.add_argument("--plot", default=None, help="RR-curve PNG (default OUT/rr_curves.png)")
    p.add_argument("--save-pairs", default=None, metavar="FILE",
                   help="write every pair (seq, i, j, estimate, ground truth): .npz or .txt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _fmt(x: float, nd: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def summary_row(s) -> dict:
    """JSON-friendly scalar part of a metrics.registration_summary dict."""
    return {k: (None if isinstance(s[k], float) and math.isnan(s[k]) else s[k])
            for k in ("pairs", "successes", "rr", "rte_mean", "rte_std", "rre_mean", "rre_std")}


def run(args) -> int:
    import numpy as np
    import torch
    from tqdm import tqdm

    from ..data.kitti import KittiFormatError, KittiSequence
    from ..metrics import recall_curve_plot, registration_summary
    from ..registrar import InsufficientPointsError

    if args.gap < 1 or args.stride < 1 or args.batch < 1:
        raise CliError("--gap, --stride and --batch must be >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    seqs = []
    for s in args.seqs:
        try:
            seq = KittiSequence(args.kitti, s)
        except KittiFormatError as exc:
            raise CliError(str(exc)) from None
        if not seq.has_ground_truth:
            raise CliError(f"sequence {seq.seq} has no ground truth (poses/{seq.seq}.txt): cannot evaluate")
        seqs.append(seq)
    reg = load_registrar(args.weights, args.device)

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    per_seq, all_levels, all_gt, rows, ms_all = OrderedDict(), [], [], [], []
    for seq in seqs:
        pairs = seq.pairs(args.gap)[:: args.stride]
        if args.max_pairs:
            pairs = pairs[: args.max_pairs]
        if not pairs:
            raise CliError(f"sequence {seq.seq}: no pairs at gap {args.gap} ({len(seq)} scans)")
        cache: "OrderedDict[int, np.ndarray]" = OrderedDict()

        def scan(i):
            if i not in cache:
                cache[i] = seq.scan(i)
                if len(cache) > 2 * args.gap + 2 * args.batch + 2:
                    cache.popitem(last=False)
            return cache[i]

        levels, gts, ms = [], [], []
        bar = tqdm(total=len(pairs), desc=f"eval seq {seq.seq}", unit="pair", disable=args.no_progress)
        for b in range(0, len(pairs), args.batch):
            chunk = pairs[b:b + args.batch]
            try:
                lv, t_ms = reg.register_batch([scan(j) for _, j in chunk], [scan(i) for i, _ in chunk])
            except InsufficientPointsError as exc:
                print(f"WARNING: seq {seq.seq} pairs {chunk[0]}..: {exc}; counted as failures")
                lv = np.full((len(chunk), 4, 4, 4), np.nan)
                t_ms = float("nan")
            levels.append(lv)
            ms.extend([t_ms] * len(chunk))
            gts.extend(seq.pair_gt(i, j) for i, j in chunk)
            bar.update(len(chunk))
        bar.close()
        levels = np.concatenate(levels)          # (P, 4 levels, 4, 4)
        gts = np.stack(gts)
        per_seq[seq.seq] = {
            "levels": {LEVEL_NAMES[k]: registration_summary(levels[:, k], gts) for k in range(4)},
            "ms_per_pair": float(np.nanmedian(ms)) if np.isfinite(ms).any() else float("nan"),
            "pairs": pairs,
        }
        all_levels.append(levels)
        all_gt.append(gts)
        ms_all.extend(ms)
        rows.extend((seq.seq, i, j) for i, j in pairs)

    levels = np.concatenate(all_levels)
    gts = np.concatenate(all_gt)
    overall = {LEVEL_NAMES[k]: registration_summary(levels[:, k], gts) for k in range(4)}
    ms_overall = float(np.nanmedian(ms_all)) if np.isfinite(ms_all).any() else float("nan")

    # ---- report -------------------------------------------------------------------------------
    wname = str(reg.weights_path) if reg.trained else "UNTRAINED"
    print(f"\nregformer eval  root={args.kitti}  gap={args.gap}  weights={wname}  device={reg.device}")
    print(f"success: RTE < {protocol.RTE_THRESHOLD_M} m and RRE < {protocol.RRE_THRESHOLD_DEG} deg; "
          "means / stds over successful pairs; level 0 = refined output, 3 = coarsest "
          "(the overall rows give every level)")
    hdr = f"{'seq':>7} {'level':>5} {'pairs':>6} {'RR %':>7} {'RTE m':>14} {'RRE deg':>14} {'ms/pair':>8}"
    print(hdr)
    print("-" * len(hdr))
    for name, block, ms_v in [*((s, v["levels"], v["ms_per_pair"]) for s, v in per_seq.items()),
                              ("overall", overall, ms_overall)]:
        for lvl in (("0", "1", "2", "3") if name == "overall" else ("0", "3")):
            s = block[lvl]
            print(f"{name:>7} {lvl:>5} {s['pairs']:>6} {100 * s['rr']:>7.2f} "
                  f"{_fmt(s['rte_mean']):>6} ± {_fmt(s['rte_std']):<5} "
                  f"{_fmt(s['rre_mean']):>6} ± {_fmt(s['rre_std']):<5} {_fmt(ms_v, 1):>8}")
    res = {
        "root": str(args.kitti), "gap": args.gap, "stride": args.stride, "weights": wname,
        "device": str(reg.device), "thresholds": {"rte_m": protocol.RTE_THRESHOLD_M,
                                                  "rre_deg": protocol.RRE_THRESHOLD_DEG},
        "sequences": {s: {"ms_per_pair": v["ms_per_pair"],
                          "levels": {k: summary_row(x) for k, x in v["levels"].items()}}
                      for s, v in per_seq.items()},
        "overall": {"ms_per_pair": ms_overall, "levels": {k: summary_row(x) for k, x in overall.items()}},
    }
    json_path = Path(args.json) if args.json else out / "eval.json"
    json_path.write_text(json.dumps(res, indent=2))
    plot_path = Path(args.plot) if args.plot else out / "rr_curves.png"
    curves = {f"seq {s}": (v["levels"]["0"]["rte"], v["levels"]["0"]["rre"]) for s, v in per_seq.items()}
    curves["overall (level 0)"] = (overall["0"]["rte"], overall["0"]["rre"])
    curves["overall (level 3)"] = (overall["3"]["rte"], overall["3"]["rre"])
    recall_curve_plot(curves, plot_path, title=f"Registration recall, gap {args.gap}")
    print(f"\nwrote {json_path} and {plot_path}")
    if args.save_pairs:
        save_pairs(args.save_pairs, rows, levels, gts)
        print(f"wrote {len(rows)} pairs to {args.save_pairs}")
    return 0


def save_pairs(path: str, rows, levels, gts) -> None:
    """Every pair: sequence, target index i, source index j, estimate (level 0) and ground truth.

    .npz: arrays seq, i, j, T_est (P,4,4), T_gt (P,4,4), T_levels (P,4,4,4).
    .txt: one line per pair: seq i j, then the 12 numbers of T_est's top 3 x 4, then T_gt's.
    """
    import numpy as np

    seq = np.array([r[0] for r in rows])
    i = np.array([r[1] for r in rows])
    j = np.array([r[2] for r in rows])
    if str(path).endswith(".npz"):
        np.savez_compressed(path, seq=seq, i=i, j=j, T_est=levels[:, -1], T_gt=gts, T_levels=levels)
        return
    with open(path, "w") as f:
        f.write("# seq i j T_est[0:3,0:4] (12, row-major) T_gt[0:3,0:4] (12)\n")
        for (s, a, b), Te, Tg in zip(rows, levels[:, -1], gts):
            nums = " ".join(f"{v:.9e}" for v in np.concatenate([Te[:3].ravel(), Tg[:3].ravel()]))
            f.write(f"{s} {a} {b} {nums}\n")
