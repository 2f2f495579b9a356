"""``regformer eval``: the paper's pair-registration protocol (DGR / HRegNet, spec section 8).

For each sequence: pairs (i, i + gap), RR with RTE < 2 m and RRE < 5 deg, RTE / RRE mean and
std over successful pairs, ms per pair; for the network's levels (3 = BAT + head only, 0 =
fully refined) and, side by side, for the registration pipeline's final estimate (network
proposals refined and verified by GICP; a rejected pair counts as a failure); accepted /
rejected counts and false rejects; a table per sequence and overall, a JSON file, the RR-curve
plot, and optionally every pair's estimates, accept flag and ground truth (``--save-pairs``)
so the numbers can be recomputed independently.
"""
from __future__ import annotations

import argparse
import sys
import dataclasses
import json
import math
from collections import OrderedDict
from pathlib import Path

from .. import protocol
from .main import CliError, add_pipeline_arguments, load_pipeline

LEVEL_NAMES = ("3", "2", "1", "0")
#: Row name of the pipeline's final estimate in the tables and JSON.
FINAL = "final"


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--kitti", required=True, metavar="ROOT|BAG|PCD_DIR",
                   help="KITTI-layout dataset root, or a rosbag2 bag (scans of --topic, ground "
                        "truth from --gt-topic) or a folder of .pcd scans (reference poses from "
                        "--poses): those are converted once into the cache and evaluated as "
                        "sequence 00")
    p.add_argument("--topic", default="/points", help="bag PointCloud2 topic (default /points)")
    p.add_argument("--gt-topic", default="/ground_truth",
                   help="bag ground-truth nav_msgs/Odometry topic (default /ground_truth)")
    p.add_argument("--poses", metavar="FILE",
                   help="PCD folder: reference poses, KITTI rows in the LiDAR frame")
    p.add_argument("--seqs", nargs="+", default=list(protocol.KITTI_TEST_SEQS),
                   help=f"sequences to evaluate (default: {' '.join(protocol.KITTI_TEST_SEQS)})")
    p.add_argument("--gap", type=int, default=protocol.PAPER_GAP,
                   help=f"pair gap: target i, source i + gap (default {protocol.PAPER_GAP})")
    p.add_argument("--stride", type=int, default=1, help="use every STRIDE-th pair (default 1)")
    p.add_argument("--max-pairs", type=int, default=None, help="at most this many pairs per sequence")
    p.add_argument("--weights", default="default", help="weight file (default: shipped weights)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
    p.add_argument("--batch", type=int, default=1,
                   help="pairs per forward pass, with --refine none only (default 1)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", default="eval_out", help="output folder (default eval_out/)")
    p.add_argument("--json", default=None, help="JSON results file (default OUT/eval.json)")
    p.add_argument("--plot", default=None, help="RR-curve PNG (default OUT/rr_curves.png)")
    p.add_argument("--save-pairs", default=None, metavar="FILE",
                   help="write every pair (seq, i, j, estimate, ground truth): .npz or .txt")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_pipeline_arguments(p)


def _fmt(x: float, nd: int = 3) -> str:
    return "-" if x is None or (isinstance(x, float) and math.isnan(x)) else f"{x:.{nd}f}"


def summary_row(s) -> dict:
    """JSON-friendly scalar part of a metrics.registration_summary dict."""
    keys = ("pairs", "successes", "rr", "rte_mean", "rte_std", "rre_mean", "rre_std",
            "along_mean", "along_abs_mean", "across_mean",
            "accepted", "rejected", "false_rejects", "false_accepts")
    return {k: (None if isinstance(s[k], float) and math.isnan(s[k]) else s[k])
            for k in keys if k in s}


def _set_heading(reg, seq, args, pipe) -> None:
    """--heading for one sequence: auto measures its driving direction on its first scans with
    GICP alone (``odometry.runner.measure_heading``: what the node does online, and no ground
    truth), a number sets it, off turns nothing."""
    mode = args.heading
    if mode == "auto":
        from ..odometry.runner import kitti_frames, measure_heading
        est = measure_heading(kitti_frames(seq), pipe.refine_config)
        reg.set_heading(est.heading_deg or 0.0)
        print(f"seq {seq.seq}: {est.describe()}", file=sys.stderr)
    else:
        reg.set_heading(0.0 if mode == "off" else mode)


def _evaluate_sequence(pipe, seq, pairs, args):
    """Register the pairs of one sequence -> (levels (P,4,4,4), final (P,4,4), accepted (P,),
    network ms (P,), refine ms (P,))."""
    import numpy as np
    from tqdm import tqdm

    from ..registration.pipeline import InsufficientPointsError

    P = len(pairs)
    levels = np.full((P, 4, 4, 4), np.nan)
    final = np.full((P, 4, 4), np.nan)
    accepted = np.zeros(P, bool)
    net_ms = np.full(P, np.nan)
    ref_ms = np.full(P, np.nan)
    bar = tqdm(total=P, desc=f"eval seq {seq.seq}", unit="pair", disable=args.no_progress)
    if pipe.mode == "none" and args.batch > 1:
        # the network alone, several pairs per forward pass
        for b in range(0, P, args.batch):
            chunk = pairs[b:b + args.batch]
            try:
                lv, t_ms = pipe.registrar.register_batch([seq.scan(j) for _, j in chunk],
                                                         [seq.scan(i) for i, _ in chunk])
            except InsufficientPointsError as exc:
                print(f"WARNING: seq {seq.seq} pairs {chunk[0]}..: {exc}; counted as failures")
            else:
                levels[b:b + len(chunk)] = lv
                final[b:b + len(chunk)] = lv[:, -1]
                accepted[b:b + len(chunk)] = True
                net_ms[b:b + len(chunk)] = t_ms
            bar.update(len(chunk))
        bar.close()
        return levels, final, accepted, net_ms, ref_ms

    scans: "OrderedDict[int, object]" = OrderedDict()

    def scan(i):
        # each scan is admitted once: its encoding and GICP preprocessing are reused while it
        # is a target of later pairs
        if i not in scans:
            try:
                scans[i] = pipe.admit(seq.scan(i))
            except ValueError as exc:
                scans[i] = exc
            while len(scans) > 2 * args.gap + 4:
                scans.popitem(last=False)
        if isinstance(scans[i], Exception):
            raise scans[i]
        return scans[i]

    for k, (i, j) in enumerate(pairs):
        try:
            est = pipe.register(scan(j), scan(i))
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            print(f"WARNING: seq {seq.seq} pair ({i}, {j}): {exc}; counted as a failure")
            bar.update(1)
            continue
        if est.levels is not None:
            levels[k] = est.levels
        final[k] = est.transform
        accepted[k] = est.accepted
        net_ms[k] = est.network_ms
        ref_ms[k] = est.preprocess_ms + est.refine_ms
        bar.update(1)
        if pipe.mode == "gicp":
            bar.set_postfix(rejected=int(k + 1 - accepted[:k + 1].sum()))
    bar.close()
    return levels, final, accepted, net_ms, ref_ms


def _summaries(levels, final, accepted, gts):
    """Per row (levels 3..0 of the network, and the final estimate) -> registration_summary.

    A rejected pair's final estimate counts as a failure (it is never published as a pose).
    """
    import numpy as np

    from ..metrics import registration_summary

    out = {LEVEL_NAMES[k]: registration_summary(levels[:, k], gts) for k in range(4)}
    used = np.where(accepted[:, None, None], final, np.nan)
    out[FINAL] = registration_summary(used, gts)
    raw = registration_summary(final, gts)
    out[FINAL]["accepted"] = int(accepted.sum())
    out[FINAL]["rejected"] = int((~accepted).sum())
    # a rejected pair whose estimate would have been a success: a false reject
    out[FINAL]["false_rejects"] = int((raw["success"] & ~accepted).sum())
    # an accepted pair that is not a success: a false accept
    out[FINAL]["false_accepts"] = int((~raw["success"] & accepted).sum())
    return out


def run(args) -> int:
    """Sequences -> the pipeline over their gap pairs -> the table, eval.json, the RR curves
    and (``--save-pairs``) every pair."""
    import torch

    if args.gap < 1 or args.stride < 1 or args.batch < 1:
        raise CliError("--gap, --stride and --batch must be >= 1")
    if args.threads:
        torch.set_num_threads(args.threads)
    seqs = _load_sequences(args)

    def first_scans():    # the first scans of the first sequence (sensor auto votes on them)
        from ..sensors import DETECT_TRIES
        return [seqs[0].scan(i) for i in range(min(DETECT_TRIES, len(seqs[0])))]

    pipe = load_pipeline(args, sample=first_scans)
    if args.batch > 1 and pipe.mode != "none":
        print("note: --batch applies to --refine none only; pairs go one by one through the "
              "pipeline")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ev = _evaluate_all(pipe, seqs, args)
    _print_table(args, pipe, ev)
    _write_outputs(args, pipe, ev, out)
    return 0


def _load_sequences(args) -> list:
    """``--kitti`` (a KITTI root, a bag or a PCD folder, converted once) and ``--seqs`` -> the
    sequences, each with ground truth (CliError otherwise)."""
    from ..data.inputs import as_kitti
    from ..data.kitti import KittiFormatError, KittiSequence

    try:
        root, seq0 = as_kitti(args.kitti, None, args.topic, args.gt_topic, args.poses,
                              progress=not args.no_progress)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if seq0 is not None:
        print(f"{args.kitti}: converted to {root} (sequence {seq0})", file=sys.stderr)
        args.kitti, args.seqs = root, [seq0]
    seqs = []
    for s in args.seqs:
        try:
            seq = KittiSequence(args.kitti, s)
        except KittiFormatError as exc:
            raise CliError(str(exc)) from None
        if not seq.has_ground_truth:
            raise CliError(f"sequence {seq.seq} has no ground truth (poses/{seq.seq}.txt): cannot evaluate")
        seqs.append(seq)
    return seqs


def _evaluate_all(pipe, seqs, args) -> dict:
    """Every sequence's gap pairs through the pipeline -> {per_seq (summaries, timings,
    heading per sequence), overall, net_ms / ref_ms (overall medians), rows (seq, i, j),
    levels (P, 4, 4, 4), final (P, 4, 4), accepted (P,), gts (P, 4, 4)}."""
    import numpy as np

    reg = pipe.registrar
    per_seq = OrderedDict()
    all_levels, all_final, all_acc, all_gt, rows, net_all, ref_all = [], [], [], [], [], [], []
    for seq in seqs:
        pairs = seq.pairs(args.gap)[:: args.stride]
        if args.max_pairs:
            pairs = pairs[: args.max_pairs]
        if not pairs:
            raise CliError(f"sequence {seq.seq}: no pairs at gap {args.gap} ({len(seq)} scans)")
        _set_heading(reg, seq, args, pipe)
        levels, final, accepted, net_ms, ref_ms = _evaluate_sequence(pipe, seq, pairs, args)
        gts = np.stack([seq.pair_gt(i, j) for i, j in pairs])
        per_seq[seq.seq] = {"levels": _summaries(levels, final, accepted, gts),
                            "network_ms": _median(net_ms), "refine_ms": _median(ref_ms),
                            "heading_deg": reg.heading_deg}
        all_levels.append(levels)
        all_final.append(final)
        all_acc.append(accepted)
        all_gt.append(gts)
        net_all.append(net_ms)
        ref_all.append(ref_ms)
        rows.extend((seq.seq, i, j) for i, j in pairs)
    ev = {"per_seq": per_seq, "rows": rows, "levels": np.concatenate(all_levels),
          "final": np.concatenate(all_final), "accepted": np.concatenate(all_acc),
          "gts": np.concatenate(all_gt), "net_ms": _median(np.concatenate(net_all)),
          "ref_ms": _median(np.concatenate(ref_all))}
    ev["overall"] = _summaries(ev["levels"], ev["final"], ev["accepted"], ev["gts"])
    return ev


def _weights_name(reg) -> str:
    return str(reg.weights_path) if reg.trained else "UNTRAINED"


def _print_table(args, pipe, ev: dict) -> None:
    """The per-sequence and overall table, per network level and the pipeline's final row,
    and the along / across-track errors."""
    reg, per_seq, overall = pipe.registrar, ev["per_seq"], ev["overall"]
    print(f"\nregformer eval  root={args.kitti}  gap={args.gap}  weights={_weights_name(reg)}  "
          f"device={reg.device}  refine={pipe.mode}")
    print(f"pipeline: {pipe.describe()}")
    print(f"success: RTE < {protocol.RTE_THRESHOLD_M} m and RRE < {protocol.RRE_THRESHOLD_DEG} deg; "
          "means / stds over successful pairs; rows: network levels 3 (coarsest) .. 0 (network "
          "output), 'final' = the pipeline's verified estimate (a rejected pair is a failure)")
    hdr = (f"{'seq':>7} {'row':>5} {'pairs':>6} {'RR %':>7} {'RTE m':>15} {'RRE deg':>15} "
           f"{'ms':>7} {'acc':>5} {'rej':>4} {'FR':>3} {'FA':>3}")
    print(hdr)
    print("-" * len(hdr))
    show = _shown_rows(pipe)
    for name, block, ms_net, ms_ref in [
            *((s, v["levels"], v["network_ms"], v["refine_ms"]) for s, v in per_seq.items()),
            ("overall", overall, ev["net_ms"], ev["ref_ms"])]:
        for row in (show if name == "overall" else ("0", "3") + show[4:]):
            s = block[row]
            ms_v = ms_ref if row == FINAL else ms_net
            extra = (f" {s['accepted']:>5} {s['rejected']:>4} {s['false_rejects']:>3} "
                     f"{s['false_accepts']:>3}" if row == FINAL else "")
            print(f"{name:>7} {row:>5} {s['pairs']:>6} {100 * s['rr']:>7.2f} "
                  f"{_fmt(s['rte_mean'], 4):>7} ± {_fmt(s['rte_std'], 4):<6} "
                  f"{_fmt(s['rre_mean'], 4):>7} ± {_fmt(s['rre_std'], 4):<6} "
                  f"{_fmt(ms_v, 1):>7}{extra}")
    print("along / across the true motion (m, mean over successful pairs that moved; "
          "along > 0: overshoot):")
    for name, block in [*((s, v["levels"]) for s, v in per_seq.items()), ("overall", overall)]:
        for row in ("0",) + show[4:]:
            s = block[row]
            print(f"{name:>7} {row:>5}  along {_fmt(s['along_mean'], 4):>8} "
                  f"(|along| {_fmt(s['along_abs_mean'], 4)})  across {_fmt(s['across_mean'], 4)}")
    if pipe.mode == "gicp":
        print("ms: network rows = network per pair; final = GICP preprocessing + refinement per "
              "pair (each scan preprocessed once); acc / rej = accepted / rejected pairs, FR = "
              "false rejects (rejected but correct), FA = false accepts (accepted but wrong)")


def _shown_rows(pipe) -> tuple:
    return ("3", "2", "1", "0") + ((FINAL,) if pipe.mode == "gicp" else ())


def _write_outputs(args, pipe, ev: dict, out: Path) -> None:
    """eval.json (``--json``), the RR curves (``--plot``) and ``--save-pairs``."""
    from ..metrics import recall_curve_plot

    reg, per_seq, overall = pipe.registrar, ev["per_seq"], ev["overall"]
    res = {
        "root": str(args.kitti), "gap": args.gap, "stride": args.stride,
        "weights": _weights_name(reg),
        "device": str(reg.device), "refine": pipe.mode, "pipeline": pipe.describe(),
        "refine_config": (None if pipe.refine_config is None
                          else dataclasses.asdict(pipe.refine_config)),
        "thresholds": {"rte_m": protocol.RTE_THRESHOLD_M, "rre_deg": protocol.RRE_THRESHOLD_DEG},
        "sequences": {s: {"network_ms": v["network_ms"], "refine_ms": v["refine_ms"],
                          "heading_deg": v["heading_deg"],
                          "levels": {k: summary_row(x) for k, x in v["levels"].items()}}
                      for s, v in per_seq.items()},
        "overall": {"network_ms": ev["net_ms"], "refine_ms": ev["ref_ms"],
                    "levels": {k: summary_row(x) for k, x in overall.items()}},
    }
    json_path = Path(args.json) if args.json else out / "eval.json"
    json_path.write_text(json.dumps(res, indent=2))
    plot_path = Path(args.plot) if args.plot else out / "rr_curves.png"
    top = FINAL if pipe.mode == "gicp" else "0"
    curves = {f"seq {s} ({top})": (v["levels"][top]["rte"], v["levels"][top]["rre"])
              for s, v in per_seq.items()}
    if pipe.mode == "gicp":
        curves["overall (final, pipeline)"] = (overall[FINAL]["rte"], overall[FINAL]["rre"])
    curves["overall (network level 0)"] = (overall["0"]["rte"], overall["0"]["rre"])
    curves["overall (network level 3)"] = (overall["3"]["rte"], overall["3"]["rre"])
    recall_curve_plot(curves, plot_path, title=f"Registration recall, gap {args.gap}")
    print(f"\nwrote {json_path} and {plot_path}")
    if args.save_pairs:
        save_pairs(args.save_pairs, ev["rows"], ev["levels"], ev["gts"], ev["final"],
                   ev["accepted"])
        print(f"wrote {len(ev['rows'])} pairs to {args.save_pairs}")


def _median(x) -> float:
    import numpy as np

    x = np.asarray(x, dtype=np.float64)
    return float(np.nanmedian(x)) if np.isfinite(x).any() else float("nan")


def save_pairs(path: str, rows, levels, gts, final=None, accepted=None) -> None:
    """Every pair: sequence, target index i, source index j, estimates and ground truth.

    .npz: arrays seq, i, j, T_est (P,4,4) = the pipeline's final estimate (the network's level
    0 with --refine none), accepted (P,) bool, T_gt (P,4,4), T_levels (P,4,4,4) = the network's
    levels 3, 2, 1, 0.
    .txt: one line per pair: seq i j accepted, then the 12 numbers of T_est's top 3 x 4, then
    T_gt's.
    """
    import numpy as np

    if final is None:
        final = levels[:, -1]
    if accepted is None:
        accepted = np.ones(len(rows), bool)
    seq = np.array([r[0] for r in rows])
    i = np.array([r[1] for r in rows])
    j = np.array([r[2] for r in rows])
    if str(path).endswith(".npz"):
        np.savez_compressed(path, seq=seq, i=i, j=j, T_est=final, accepted=accepted, T_gt=gts,
                            T_levels=levels)
        return
    with open(path, "w") as f:
        f.write("# seq i j accepted T_est[0:3,0:4] (12, row-major) T_gt[0:3,0:4] (12)\n")
        for (s, a, b), ok, Te, Tg in zip(rows, accepted, final, gts):
            nums = " ".join(f"{v:.9e}" for v in np.concatenate([Te[:3].ravel(), Tg[:3].ravel()]))
            f.write(f"{s} {a} {b} {int(ok)} {nums}\n")
