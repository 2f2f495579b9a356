#!/usr/bin/env python3
"""Adaptation on real unlabelled drives, measured on the halves it never saw.

Each drive K given as ROOT:SEQ (KITTI layout, reference poses used only to score) is split in
two (with one drive, K = 0 and S = the number of --strides):
  unlabelled/ sequence K*S     the first half, WITHOUT poses (the pipeline's verified poses,
                               the pseudo labels, are the training targets);
              K*S+1 ..         the same half at every 2nd (3rd, ...) scan (--strides): the
                               same gaps then span the larger motions a faster drive has;
              sequence 10+K    a fresh simulated town of the drive's sensor WITH its poses
                               (--rehearse-seed + K): rehearsal, labelled simulated pairs next
                               to the real ones in every epoch; with --rehearse-towns N,
                               sequences 10+K*N .. 10+K*N+N-1, seeds + 1000 j for town j;
  heldout/    sequence K       the second half with its reference poses (never trained on);
  firsthalf/  sequence K       the first half with its reference poses (scores the teacher).
With --val-frac F the steps are chosen on data the training never sees: the last F of each
first half is left out of unlabelled/ and written to
  val/        sequence K       that part, with the TEACHER's poses (its trajectory from
                               ``regformer run``: no reference pose is read), and
              sequence 20+j    --val-towns labelled simulated towns (kitti preset, seeds
                               --val-seed + j: v4's own validation seeds);
training validates the network alone on all of them every --val-every steps and the best
checkpoint (pooled RR, then RTE) becomes the adapted weights. The shipped weights are scored
on the same val/ part, so "do not adapt" is a choice too. Run it once per learning rate and
pick the rate on val/ (``val`` in the JSON), then read the held-out half.
Then: the network alone (``--refine none``) on each held-out half before; ``regformer train
--pseudo-labels --init WEIGHTS --sensor S`` (``auto`` when the drives' sensors differ: one per
sequence) for ``--time-limit`` (resumable: ``--resume auto``); the same evaluation after; the
teacher's labels against the withheld reference.

    .venv/bin/python benchmarks/adaptation_real.py --seq .cache/real/hdl32e:00 --sensor hdl32e \\
        --work .cache/adapt_hdl32e --time-limit 25m --strides 1 2 --eval-gap 5 10 \\
        --json docs/adaptation/real_hdl32e.json
    .venv/bin/python benchmarks/adaptation_real.py --seq .cache/real/hdl32e:00 \\
        .cache/real/kitti_raw:00 --sensor hdl32e hdl64e --work .cache/adapt_joint ...
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from regformer_ros.data.kitti import KittiSequence, write_calib, write_poses  # noqa: E402
from regformer_ros.data.recipes import randomized_dataset  # noqa: E402
from regformer_ros.data.simulate import SimConfig, simulate_sequence  # noqa: E402
from regformer_ros.protocol import SENSOR_PRESETS  # noqa: E402
from regformer_ros.train import read_metrics  # noqa: E402
from regformer_ros.train.checkpoint import load_checkpoint  # noqa: E402

import _adaptation  # noqa: E402
from _adaptation import teacher_errors  # noqa: E402
DEFAULT_WEIGHTS = str(REPO / "regformer_ros/weights/regformer_synthetic.pt")


def write_part(seq: KittiSequence, out: Path, frames, poses: bool, sid: str = "00") -> None:
    """Frames of ``seq`` as sequence ``sid`` under ``out`` (scans linked, stamps and calib
    copied, poses only if asked)."""
    frames = list(frames)
    d = out / "sequences" / sid
    vel = d / "velodyne"
    if d.is_dir():
        shutil.rmtree(d)
    (out / "poses" / f"{sid}.txt").unlink(missing_ok=True)
    vel.mkdir(parents=True)
    for k, i in enumerate(frames):
        os.symlink(seq.scan_paths[i].resolve(), vel / f"{k:06d}.bin")
    np.savetxt(d / "times.txt", seq.times[frames] - seq.times[frames[0]], fmt="%.6f")
    write_calib(d / "calib.txt", seq.Tr)
    if poses:
        P = seq.poses_cam[frames]
        write_poses(out / "poses" / f"{sid}.txt", P)


def link_sequence(src: Path, dst: Path, sid: str, new: str) -> None:
    """Sequence ``sid`` of ``src`` visible as ``new`` under ``dst`` (symlinks)."""
    d = dst / "sequences" / new
    if d.is_symlink() or d.exists():
        shutil.rmtree(d) if d.is_dir() and not d.is_symlink() else d.unlink()
    d.parent.mkdir(parents=True, exist_ok=True)
    os.symlink((src / "sequences" / sid).resolve(), d)
    (dst / "poses").mkdir(exist_ok=True)
    pose = dst / "poses" / f"{new}.txt"
    pose.unlink(missing_ok=True)
    os.symlink((src / "poses" / f"{sid}.txt").resolve(), pose)


def write_teacher_part(seq: KittiSequence, out: Path, frames, weights: str, sensor: str,
                       sid: str) -> None:
    """Frames of ``seq`` as sequence ``sid`` under ``out`` with the teacher's poses: the
    pipeline's trajectory (``regformer run``, network + GICP + local map) written as
    ``poses/SID.txt``; the reference poses are not read."""
    write_part(seq, out, frames, poses=False, sid=sid)
    (out / "poses").mkdir(exist_ok=True)
    subprocess.run(_adaptation.R + ["run", "--kitti", str(out), "--seq", sid, "--weights",
                                    weights, "--sensor", sensor, "--format", "kitti",
                                    "--out", str(out / "poses" / f"{sid}.txt"), "--no-progress"],
                   check=True, stdout=subprocess.DEVNULL)


def val_scores(work: Path, seqs, sensors: dict, weights: str, gaps, tag: str) -> dict:
    """The network alone on each val/ sequence and gap, plus the pooled RR over all pairs."""
    out, pooled = {}, [0.0, 0]
    for v in seqs:
        for g in gaps:
            r = evaluate(work / "val", v, weights, g, sensors.get(v, "kitti"),
                         work / f"eval_val_{tag}_{v}_{g}")
            out[f"{v}_gap{g}"] = r
            pooled[0] += r["rr"] * r["pairs"]
            pooled[1] += r["pairs"]
    out["pooled_rr"] = pooled[0] / max(pooled[1], 1)
    out["pooled_pairs"] = pooled[1]
    return out


def evaluate(root: Path, sid: str, weights: str, gap: int, sensor: str, out: Path) -> dict:
    """The network alone on sequence ``sid`` of ``root``, seen as ``sensor`` -> RR etc."""
    return _adaptation.evaluate(root, weights, gap, out, sid=sid, quiet_stderr=True,
                                extra=["--sensor", sensor, "--backend", "eager"])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seq", required=True, nargs="+", metavar="ROOT:SEQ",
                   help="the real drive(s); several train one set of weights on all of them "
                        "(each held-out half is sequence K of WORK/heldout)")
    p.add_argument("--sensor", required=True, nargs="+",
                   help="the sensor preset of each drive (or auto)")
    p.add_argument("--work", required=True, help="work folder")
    p.add_argument("--weights", default=DEFAULT_WEIGHTS, help="before / teacher / --init")
    p.add_argument("--rehearse-seed", type=int, default=8301,
                   help="seed of the labelled simulated town trained next to the real pairs, "
                        "one per drive (seed + K; 0 = no rehearsal)")
    p.add_argument("--rehearse-frames", type=int, default=60)
    p.add_argument("--rehearse-towns", type=int, default=1,
                   help="rehearsal towns per drive (town j: seed --rehearse-seed + K + 1000 j)")
    p.add_argument("--rehearse-v4", type=int, default=0, metavar="FRAMES",
                   help="rehearsal at scale: v4's own 32 training sequences regenerated from "
                        "their recipe and seeds (scripts/make_randomized_dataset.sh: random "
                        "randomised towns 1100-1123, the street 1000-1007) with FRAMES scans "
                        "each, as sequences 60-91 (0 = off)")
    p.add_argument("--l2sp", type=float, default=0.0, metavar="W",
                   help="L2-SP toward --weights (regformer train --l2sp W; 0 = off)")
    p.add_argument("--distill", type=float, default=0.0, metavar="W",
                   help="distillation from --weights on the labelled (simulated) pairs "
                        "(regformer train --distill W; 0 = off)")
    p.add_argument("--rehearse-sensor", default=None,
                   help="sensor preset of the rehearsal towns (default: each drive's own, so "
                        "the simulated pairs fill the same image as the real ones; kitti if "
                        "auto)")
    p.add_argument("--time-limit", default="30m")
    p.add_argument("--max-steps", type=int, default=None,
                   help="stop after this many optimiser steps (with --time-limit, whichever "
                        "comes first: a step budget keeps runs comparable on a loaded machine)")
    p.add_argument("--lr", type=float, default=5e-5)
    p.add_argument("--gaps", type=int, nargs="+", default=list(range(1, 11)))
    p.add_argument("--strides", type=int, nargs="+", default=[1],
                   help="copies of the unlabelled half at these scan strides (1 2: the gaps "
                        "also cover twice the motion)")
    p.add_argument("--eval-gap", type=int, nargs="+", default=[5])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--val-frac", type=float, default=0.0,
                   help="leave the last FRAC of each first half out of training, labelled by "
                        "the teacher, and keep the best checkpoint on it (0: last checkpoint)")
    p.add_argument("--val-towns", type=int, default=1,
                   help="with --val-frac: labelled simulated validation towns")
    p.add_argument("--val-seed", type=int, default=2100)
    p.add_argument("--val-frames", type=int, default=40)
    p.add_argument("--val-every", type=int, default=100)
    p.add_argument("--val-gaps", type=int, nargs="+", default=[5, 10])
    p.add_argument("--json", default=None)
    args = p.parse_args(argv)
    if len(args.sensor) not in (1, len(args.seq)):
        p.error("give one --sensor, or one per --seq")
    sensors = args.sensor * len(args.seq) if len(args.sensor) == 1 else args.sensor

    work = Path(args.work)
    drives, train_seqs = [], []
    ns = len(args.strides)
    for k, (spec, sensor) in enumerate(zip(args.seq, sensors)):
        root, _, sid = spec.rpartition(":")
        seq = KittiSequence(root, sid)
        half = len(seq) // 2
        cut = half - int(round(args.val_frac * half))   # training scans: 0 .. cut-1
        drives.append({"drive": spec, "scans": len(seq), "half": half, "train_scans": cut,
                       "sensor": sensor,
                       "heldout": f"{k:02d}", "unlabelled": [f"{k * ns + i:02d}" for i in range(ns)],
                       "before": {}, "after": {}})
        train_seqs += drives[-1]["unlabelled"]
        if not (work / "heldout" / "poses" / f"{k:02d}.txt").is_file():
            for i, stride in enumerate(args.strides):
                write_part(seq, work / "unlabelled", range(0, cut, stride), poses=False,
                           sid=f"{k * ns + i:02d}")
            if cut < half:
                write_teacher_part(seq, work / "val", range(cut, half), args.weights, sensor,
                                   sid=f"{k:02d}")
            write_part(seq, work / "firsthalf", range(0, half), poses=True, sid=f"{k:02d}")
            write_part(seq, work / "heldout", range(half, len(seq)), poses=True, sid=f"{k:02d}")
        for j in range(args.rehearse_towns if args.rehearse_seed else 0):
            rid = f"{10 + k * args.rehearse_towns + j:02d}"
            train_seqs.append(rid)
            if not (work / "unlabelled" / "poses" / f"{rid}.txt").is_file():
                name = args.rehearse_sensor or (sensor if sensor in SENSOR_PRESETS else "kitti")
                simulate_sequence(work / "unlabelled", rid,
                                  SimConfig(seed=args.rehearse_seed + k + 1000 * j,
                                            frames=args.rehearse_frames, scene="random",
                                            randomize=True, sensor=SENSOR_PRESETS[name]),
                                  progress=False, overwrite=True)
    v4_train = [r for r in randomized_dataset() if r.split == "train"]
    for j, r in enumerate(v4_train if args.rehearse_v4 else []):   # v4's own recipe
        rid = f"{60 + j:02d}"
        train_seqs.append(rid)
        if not (work / "unlabelled" / "poses" / f"{rid}.txt").is_file():
            cfg = SimConfig(seed=r.seed, frames=args.rehearse_v4, scene=r.scene,
                            randomize=r.randomize)
            simulate_sequence(work / "unlabelled", rid, cfg, progress=False, overwrite=True)
    val_seqs = []
    if args.val_frac > 0:
        val_seqs = [d["heldout"] for d in drives]
        for j in range(args.val_towns):
            vid = f"{20 + j:02d}"
            val_seqs.append(vid)
            if not (work / "val" / "poses" / f"{vid}.txt").is_file():
                simulate_sequence(work / "val", vid,
                                  SimConfig(seed=args.val_seed + j, frames=args.val_frames,
                                            scene="random", randomize=True,
                                            sensor=SENSOR_PRESETS["kitti"]),
                                  progress=False, overwrite=True)
    res = {"drives": drives, "weights": args.weights, "rehearse_seed": args.rehearse_seed,
           "rehearse_towns": args.rehearse_towns, "rehearse_frames": args.rehearse_frames,
           "rehearse_sensor": args.rehearse_sensor or "each drive's", "lr": args.lr,
           "gaps": args.gaps, "strides": args.strides, "time_limit": args.time_limit,
           "max_steps": args.max_steps, "val_frac": args.val_frac,
           "rehearse_v4_frames": args.rehearse_v4, "l2sp": args.l2sp,
           "distill": args.distill}
    val_sensors = {d["heldout"]: d["sensor"] for d in drives}
    if val_seqs:
        res["val"] = {"seqs": val_seqs, "gaps": args.val_gaps,
                      "before": val_scores(work, val_seqs, val_sensors, args.weights,
                                           args.val_gaps, "before")}
        print(f"val/ before: {res['val']['before']}", flush=True)
    for d in drives:
        for g in args.eval_gap:
            d["before"][g] = evaluate(work / "heldout", d["heldout"], args.weights, g,
                                      d["sensor"], work / f"eval_before_{d['heldout']}_{g}")
            print(f"{d['drive']} before, held-out half, gap {g}: {d['before'][g]}", flush=True)
    run = work / "run"
    t0 = time.perf_counter()
    train_sensor = sensors[0] if len(set(sensors)) == 1 else "auto"   # auto: one per sequence
    adapted = work / "adapted.pt"
    val_extra = []
    if val_seqs:   # the trainer reads one root: the val sequences are linked next to the rest
        for v in val_seqs:
            link_sequence(work / "val", work / "unlabelled", v, f"{30 + int(v):02d}")
        val_extra = ["--val-seqs", *[f"{30 + int(v):02d}" for v in val_seqs], "--val-gaps",
                     *map(str, args.val_gaps), "--val-every", str(args.val_every),
                     "--val-pairs", "0"]
    _adaptation.fine_tune(work / "unlabelled", train_seqs, args.weights, args.gaps, args.lr,
                          args.threads, run, adapted,
                          extra=["--sensor", train_sensor, "--save-every", "50",
                                 "--time-limit", args.time_limit, *val_extra,
                                 *(["--l2sp", str(args.l2sp)] if args.l2sp else []),
                                 *(["--distill", str(args.distill)] if args.distill else []),
                                 *(["--max-steps", str(args.max_steps)] if args.max_steps else [])],
                          checkpoint="best.pt" if val_seqs else "last.pt")
    res["train_s"] = round(time.perf_counter() - t0, 1)
    steps = read_metrics(run / "metrics.csv")["train"]["step"]
    res["steps"] = int(steps[-1]) if len(steps) else None
    if val_seqs:
        m = read_metrics(run / "metrics.csv")["val"]
        res["val"]["curve"] = {"step": [int(x) for x in m["step"]],
                               "rr0": [float(x) for x in m["val_rr0"]]}
        # the step of the checkpoint exported (the trainer ranks by RR, then RTE)
        res["val"]["best_step"] = int(load_checkpoint(run / "best.pt")["best_val"]["step"])
        res["val"]["after"] = val_scores(work, val_seqs, val_sensors, str(adapted),
                                         args.val_gaps, "after")
        print(f"val/ after (best step {res['val']['best_step']}): {res['val']['after']}",
              flush=True)

    from regformer_ros.data.pseudo import PseudoLabels
    for d in drives:
        lab = PseudoLabels.load(run / "pseudo_labels" / f"{d['unlabelled'][0]}.npz")
        truth = KittiSequence(work / "firsthalf", d["heldout"]).poses_lidar
        d["teacher"] = teacher_errors(lab, truth[:d["train_scans"]], max(args.gaps))
        print(f"{d['drive']} teacher (pseudo labels vs the withheld reference): {d['teacher']}")
        if val_seqs:   # the val part's teacher poses against the withheld reference
            P = KittiSequence(work / "val", d["heldout"]).poses_lidar
            lab_val = PseudoLabels(P, np.arange(len(P)) > 0)   # a trajectory: every step kept
            d["val_teacher"] = teacher_errors(lab_val, truth[d["train_scans"]:],
                                              max(args.val_gaps))
            print(f"{d['drive']} val/ teacher poses vs the withheld reference: "
                  f"{d['val_teacher']}")
        for g in args.eval_gap:
            d["after"][g] = evaluate(work / "heldout", d["heldout"], str(adapted), g,
                                     d["sensor"], work / f"eval_after_{d['heldout']}_{g}")
            print(f"{d['drive']} after, held-out half, gap {g}: {d['after'][g]}", flush=True)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(res, indent=1) + "\n")
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
