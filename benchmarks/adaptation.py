#!/usr/bin/env python3
"""Self-supervised adaptation, measured: fine-tune on the first half of a town whose poses are
withheld (pseudo labels from the pipeline), evaluate the network alone on the second half.

Steps (everything under --work):
  1. simulate one town of --frames scans (fresh seed, --scene/--randomize settings);
     frames [0, N/2) are written WITHOUT poses (unlabelled/), frames [N/2, N) with their
     ground truth (heldout/), and the first half's ground truth apart (firsthalf/, only to
     score the teacher and the fit; training never reads it);
  2. network alone (--refine none) on the second half, before: ``regformer eval``;
  3. ``regformer train --pseudo-labels --init WEIGHTS`` on the unlabelled half, exported;
  4. the same evaluation after, plus the teacher's own pair accuracy against the withheld
     truth.

    .venv/bin/python benchmarks/adaptation.py --seed 7201 --work .cache/adapt_7201 \\
        --steps 500 --json docs/adaptation/adapt_7201.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from regformer_ros.data.simulate import SimConfig, Simulator, simulate_sequence  # noqa: E402

import _adaptation  # noqa: E402
from _adaptation import teacher_errors  # noqa: E402


def evaluate(root: Path, weights: str, gap: int, out: Path) -> dict:
    return _adaptation.evaluate(root, weights, gap, out, extra=["--batch", "4"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=7201, help="town seed (default: %(default)s)")
    p.add_argument("--frames", type=int, default=400, help="scans in the town (default 400)")
    p.add_argument("--scene", default="random", help="simulator layout (default random)")
    p.add_argument("--no-randomize", action="store_true", help="no domain randomisation")
    p.add_argument("--weights", default=str(REPO / "regformer_ros/weights/regformer_synthetic.pt"),
                   help="the network before adaptation (and the teacher)")
    p.add_argument("--steps", type=int, default=500, help="fine-tuning steps (default 500)")
    p.add_argument("--lr", type=float, default=1e-4, help="fine-tuning learning rate")
    p.add_argument("--gaps", type=int, nargs="+", default=list(range(1, 11)),
                   help="fine-tuning gaps (default 1-10)")
    p.add_argument("--eval-gaps", type=int, nargs="+", default=[1, 10])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--work", default=".cache/adapt", help="work folder")
    p.add_argument("--json", default=None, help="write the results here")
    args = p.parse_args(argv)

    work = Path(args.work)
    cfg = SimConfig(seed=args.seed, frames=args.frames, scene=args.scene,
                    randomize=not args.no_randomize)
    half = args.frames // 2
    t0 = time.perf_counter()
    if not (work / "heldout" / "poses" / "00.txt").is_file():
        sim = Simulator(cfg)
        print(f"town: seed {args.seed}, layout {sim.style.layout}, {args.frames} scans "
              f"({'randomised' if cfg.randomize else 'fixed settings'})")
        for name, part, poses in (("unlabelled", range(0, half), False),
                                  ("firsthalf", range(0, half), True),
                                  ("heldout", range(half, args.frames), True)):
            simulate_sequence(work / name, "00", cfg, progress=False, overwrite=True,
                              frames=part, poses=poses, sim=sim)
    print(f"data ready in {time.perf_counter() - t0:.0f} s")

    res = {"seed": args.seed, "frames": args.frames, "scene": args.scene,
           "randomize": cfg.randomize, "weights": args.weights, "steps": args.steps,
           "lr": args.lr, "gaps": args.gaps, "before": {}, "after": {}}
    for g in args.eval_gaps:
        res["before"][g] = evaluate(work / "heldout", args.weights, g, work / f"eval_before_{g}")
        print(f"before, gap {g}: {res['before'][g]}")

    run = work / "run"
    t0 = time.perf_counter()
    adapted = work / "adapted.pt"
    _adaptation.fine_tune(work / "unlabelled", ["00"], args.weights, args.gaps, args.lr,
                          args.threads, run, adapted,
                          extra=["--max-steps", str(args.steps), "--save-every", "100"])
    res["train_s"] = round(time.perf_counter() - t0, 1)

    # the teacher's labels against the withheld truth
    from regformer_ros.data.kitti import KittiSequence
    from regformer_ros.data.pseudo import PseudoLabels

    lab = PseudoLabels.load(run / "pseudo_labels" / "00.npz")
    truth = KittiSequence(work / "firsthalf", "00").poses_lidar
    res["teacher"] = teacher_errors(lab, truth, 10)
    print(f"teacher: {res['teacher']}")
    for g in args.eval_gaps:
        res["after"][g] = evaluate(work / "heldout", str(adapted), g, work / f"eval_after_{g}")
        print(f"after, gap {g}: {res['after'][g]}")
    print(f"{'gap':>4} {'RR before':>10} {'RR after':>9} {'RTE before':>11} {'RTE after':>10} "
          f"{'RRE before':>11} {'RRE after':>10}")
    for g in args.eval_gaps:
        b, a = res["before"][g], res["after"][g]
        print(f"{g:>4} {100 * b['rr']:>9.1f}% {100 * a['rr']:>8.1f}% {b['rte_mean']:>10.3f}m "
              f"{a['rte_mean']:>9.3f}m {b['rre_mean']:>10.3f}d {a['rre_mean']:>9.3f}d")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
