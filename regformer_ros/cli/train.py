"""``regformer train``: train the network on KITTI-layout data (real KITTI or simulated).

Examples::

    # the paper's recipe on KITTI (train 00-05, validate 06-07, gap 10, batch 8, 300 epochs)
    regformer train --root /data/kitti --out runs/kitti --device cuda --amp --workers 8
    # continue it after an interruption (same next batch, same loss)
    regformer train --root /data/kitti --out runs/kitti --device cuda --amp --resume auto
    # simulated data, mixed gaps, on CPU
    regformer train --root /data/sim --train-seqs 00 01 02 --val-seqs 03 --gaps 1 2 5 10 \\
        --out runs/sim --max-steps 2000
    # several GPUs (one process each; --batch-size is per process)
    torchrun --nproc_per_node 4 -m regformer_ros.cli.main train --root /data/kitti \\
        --out runs/kitti4 --device cuda --amp
    # a small inference-only weight file from a checkpoint
    regformer train --export runs/kitti/best.pt regformer_kitti.pt
"""
from __future__ import annotations

import argparse
import dataclasses
import os
import re
import sys

from .main import CliError


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..protocol import (KITTI_TRAIN_SEQS, KITTI_VAL_SEQS, PAPER_AUGMENTATION, PAPER_GAP,
                            OptimConfig)
    from ..sensors import preset_names

    o = OptimConfig()
    d = p.add_argument_group("data")
    d.add_argument("--root", metavar="ROOT|BAG|PCD_DIR",
                   help="KITTI-layout dataset root (ROOT/sequences/XX, ROOT/poses/XX.txt), or "
                        "one recording: a rosbag2 bag (/points, ground truth from "
                        "/ground_truth if any) or a folder of .pcd scans, converted once into "
                        "the cache as sequence 00 (then trained on 00, validated on "
                        "--val-seqs if given, else without validation)")
    d.add_argument("--train-seqs", nargs="+", default=list(KITTI_TRAIN_SEQS), metavar="SEQ",
                   help="training sequences (default: %(default)s)")
    d.add_argument("--val-seqs", nargs="*", default=list(KITTI_VAL_SEQS), metavar="SEQ",
                   help="validation sequences; none given = no validation (default: %(default)s)")
    d.add_argument("--gaps", nargs="+", type=int, default=[PAPER_GAP], metavar="GAP",
                   help="training pair gaps, mixed when several (default: %(default)s)")
    d.add_argument("--val-gaps", nargs="+", type=int, default=[PAPER_GAP], metavar="GAP",
                   help="validation pair gaps (default: %(default)s)")
    d.add_argument("--no-augment", action="store_true",
                   help="no random source rotation")
    d.add_argument("--aug-yaw", type=float, default=None, metavar="DEG",
                   help=f"source rotation yaw range +-DEG (default: the paper's "
                        f"{PAPER_AUGMENTATION.yaw_deg:g})")
    d.add_argument("--aug-tilt", type=float, default=None, metavar="DEG",
                   help=f"source rotation pitch and roll range +-DEG (default: the paper's "
                        f"{PAPER_AUGMENTATION.pitch_deg:g})")
    d.add_argument("--heading", default="auto", metavar="auto|off|DEG",
                   help="turn each sequence so that it drives along +x, as the node turns the "
                        "network's input: auto (default) measures the direction from the "
                        "sequence's poses (or pseudo labels) and leaves one within 20 deg of "
                        "+x as it is; off; or degrees")
    d.add_argument("--workers", type=int, default=2,
                   help="DataLoader worker processes (read + project scans; default %(default)s)")
    d.add_argument("--project-on-device", action="store_true",
                   help="project points on the training device instead of in the workers")
    d.add_argument("--pseudo-labels", action="store_true",
                   help="self-supervised adaptation: training sequences without poses/XX.txt "
                        "are registered first with the full pipeline (network + GICP + "
                        "verification) and trained on its verified poses; pairs across a "
                        "rejected step are left out (cached in RUN_DIR/pseudo_labels)")
    d.add_argument("--teacher", default=None, metavar="WEIGHTS",
                   help="weights of the pseudo-label pipeline (default: --init, else the "
                        "shipped weights)")

    m = p.add_argument_group("model (fresh or --init; a resumed run keeps its checkpoint's)")
    m.add_argument("--sensor", default=None, choices=preset_names(), metavar="NAME",
                   help="the LiDAR of the training data: a preset (see `regformer run "
                        "--help`), auto (detect it from the first training scan) or weights; "
                        "the network sees it in its image size (--init's, else 64 x 1792) over "
                        "the sensor's FOV, as the node does (default: the image of --init, "
                        "else KITTI's)")
    m.add_argument("--beams", type=int, default=None,
                   help="network image rows (then --sensor's geometry is the image itself)")
    m.add_argument("--columns", type=int, default=None, help="network image columns (as --beams)")
    m.add_argument("--fov-up", type=float, default=None, help="override the top of the FOV, deg")
    m.add_argument("--fov-down", type=float, default=None, help="override the bottom of the FOV, deg")
    m.add_argument("--dropout", type=float, default=None,
                   help="head dropout (default: the config's, 0.5)")
    m.add_argument("--pose-solver", default=None, choices=("regress", "procrustes"),
                   help="pose at every level: 'regress' (the paper's pose head, the config "
                        "default) or 'procrustes' (soft correspondences + weighted alignment, "
                        "then the head's residual; learns far faster on small budgets)")
    m.add_argument("--l2sp", type=float, default=0.0, metavar="W",
                   help="L2-SP: add W * sum((theta - theta_init)^2) over the network's "
                        "parameters, a pull toward --init's weights against forgetting when "
                        "fine-tuning (default 0 = off)")
    m.add_argument("--distill", type=float, default=0.0, metavar="W",
                   help="distillation: add W * the pose loss between the network's outputs "
                        "and a frozen --init's on the batch's labelled pairs (the "
                        "sequences with poses; not the pseudo-labelled ones), at every "
                        "level, against forgetting when fine-tuning (default 0 = off)")
    m.add_argument("--corr-loss", type=float, default=None, metavar="W",
                   help="weight of the auxiliary correspondence loss (L1 metres of each "
                        "level's soft matches against ground truth; needs --pose-solver "
                        "procrustes; default 0)")
    m.add_argument("--init", default=None, metavar="WEIGHTS",
                   help="start from this weight file or checkpoint (fresh optimiser and step 0); "
                        "'default' = the shipped weights")

    t = p.add_argument_group("optimisation (defaults: the authors', protocol.OptimConfig)")
    t.add_argument("--epochs", type=int, default=o.epochs, help="epochs (default %(default)s)")
    t.add_argument("--max-steps", type=int, default=None,
                   help="stop after this many optimiser steps in total (default: epochs only)")
    t.add_argument("--batch-size", type=int, default=o.batch_size,
                   help="pairs per step and process (default %(default)s)")
    t.add_argument("--lr", type=float, default=o.lr, help="Adam learning rate (default %(default)s)")
    t.add_argument("--betas", type=float, nargs=2, default=list(o.betas), metavar=("B1", "B2"),
                   help="Adam betas (default %(default)s)")
    t.add_argument("--weight-decay", type=float, default=o.weight_decay,
                   help="Adam weight decay (default %(default)s)")
    t.add_argument("--lr-decay", type=float, default=o.lr_decay,
                   help="lr factor every --lr-step-epochs (default %(default)s)")
    t.add_argument("--lr-step-epochs", type=float, default=o.lr_decay_epochs,
                   help="epochs between lr decays, may be fractional (default %(default)s)")
    t.add_argument("--lr-floor", type=float, default=o.lr_floor,
                   help="lowest learning rate (default %(default)s)")
    t.add_argument("--warmup-steps", type=int, default=0,
                   help="linear lr warm-up steps (default %(default)s)")
    t.add_argument("--clip-grad", type=float, default=10.0,
                   help="max gradient norm, 0 = off (default %(default)s)")
    t.add_argument("--seed", type=int, default=0, help="model init, shuffle and augmentation seed")

    r = p.add_argument_group("run")
    r.add_argument("--out", metavar="RUN_DIR",
                   help="run directory: last.pt, best.pt, metrics.csv, curves.png")
    r.add_argument("--resume", default=None, metavar="CKPT|auto",
                   help="continue a run from a checkpoint; auto = RUN_DIR/last.pt if present")
    r.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
    r.add_argument("--amp", action="store_true", help="CUDA mixed precision (autocast)")
    r.add_argument("--amp-dtype", default="auto", choices=("auto", "bf16", "fp16"),
                   help="autocast dtype; auto = bf16 where supported, else fp16 with a grad scaler")
    r.add_argument("--threads", type=int, default=None, help="torch CPU threads of the trainer")
    r.add_argument("--val-every", type=int, default=None, metavar="STEPS",
                   help="validate every STEPS steps (default: at the end of every epoch)")
    r.add_argument("--val-pairs", type=int, default=200,
                   help="validation pairs, evenly spaced; 0 = all (default %(default)s)")
    r.add_argument("--save-every", type=int, default=200, metavar="STEPS",
                   help="write last.pt every STEPS steps (also at validations and the end)")
    r.add_argument("--log-every", type=int, default=10, metavar="STEPS",
                   help="metrics.csv row every STEPS steps (default %(default)s)")
    r.add_argument("--time-limit", default=None, metavar="T",
                   help="stop and save after this wall time: seconds, or 90m, 5h")
    r.add_argument("--quiet", action="store_true", help="no progress bar")

    e = p.add_argument_group("export (instead of training)")
    e.add_argument("--export", nargs=2, default=None, metavar=("CKPT", "OUT"),
                   help="write an inference-only weight file OUT from checkpoint CKPT and exit")
    e.add_argument("--export-dtype", default="fp16", choices=("fp16", "fp32"),
                   help="parameter storage of the exported file (default %(default)s; loads as fp32)")


def parse_duration(text: str) -> float:
    """'3600', '90m', '5h', '45s' -> seconds."""
    m = re.fullmatch(r"\s*(\d+(?:\.\d*)?)\s*([smh]?)\s*", str(text))
    if not m:
        raise CliError(f"bad --time-limit {text!r}: expected seconds or a number with s, m or h")
    return float(m.group(1)) * {"": 1, "s": 1, "m": 60, "h": 3600}[m.group(2)]


def _sensor(args):
    """-> (geometry or None, exact, per-sequence LiDARs or None): the LiDAR (exact False) or
    the image (--beams/--columns). ``--sensor auto`` detects the LiDAR of every training and
    validation sequence (first scan of each); where they differ, each sequence keeps its own
    (``TrainConfig.seq_sensors``) and the first is the one stored with the weights."""
    from ..protocol import sensor_preset
    from ..sensors import AUTO, DETECT_TRIES, WEIGHTS

    exact = args.beams is not None or args.columns is not None
    given = exact or args.fov_up is not None or args.fov_down is not None
    if args.sensor in (None, WEIGHTS) and not given:
        return None, False, None
    per_seq = None
    if args.sensor == AUTO:
        from .main import sensor_from_args
        from ..data.kitti import KittiFormatError, KittiSequence

        args.sensor_rows, args.sensor_fov, args.sensor_columns = 0, None, 0
        found = {}
        for sid in dict.fromkeys(list(args.train_seqs or ["00"]) + list(args.val_seqs or [])):
            try:
                seq = KittiSequence(args.root, sid)
            except KittiFormatError:
                continue                          # the data set reports it
            if len(seq):
                if found:
                    print(f"sequence {seq.seq}: ", end="", file=sys.stderr)
                found[seq.seq] = sensor_from_args(
                    args, sample=lambda: [seq.scan(i) for i in range(min(DETECT_TRIES,
                                                                           len(seq)))])
        base = next(iter(found.values()), None)
        if base is None or given:
            found = {}
        if len({v for v in found.values() if v is not None}) > 1:
            per_seq = {k: (v if v is not None else base) for k, v in found.items()}
            print("sensors differ between the sequences: each is projected over its own FOV "
                  "into the network's image (" + ", ".join(
                      f"{k}: {v.height} ch, {v.fov_up_deg:+.1f} to {v.fov_down_deg:+.1f} deg"
                      for k, v in per_seq.items()) + ")", file=sys.stderr)
        if base is None:
            return None, False, None
        name = None
    else:
        base, name = None, args.sensor if args.sensor not in (None, WEIGHTS) else "kitti"
    try:
        if base is None:
            base = sensor_preset(name)
        over = dict(height=args.beams, width=args.columns, fov_up_deg=args.fov_up,
                    fov_down_deg=args.fov_down)
        return sensor_preset_like(base, **over), exact, per_seq
    except ValueError as exc:
        raise CliError(str(exc)) from None


def sensor_preset_like(base, **overrides):
    from dataclasses import replace
    over = {k: v for k, v in overrides.items() if v is not None}
    return replace(base, **over) if over else base


def run(args: argparse.Namespace) -> int:
    from ..registration.registrar import WeightsError
    from ..train import TrainError, train

    if args.export:
        return _export(args)
    cfg = _train_config(args)
    try:
        res = train(cfg)
    except (TrainError, WeightsError) as exc:
        raise CliError(str(exc)) from None
    except RuntimeError as exc:
        if "CUDA is not available" in str(exc):
            raise CliError(str(exc).splitlines()[0]) from None
        raise
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"stopped ({res.stopped}) at step {res.step}, epoch {res.epoch}, "
              f"{res.wall_time_s / 3600:.2f} h in total; last: {res.last}; best: {res.best}")
    return 130 if res.stopped == "signal" else 0


def _export(args: argparse.Namespace) -> int:
    """--export CKPT OUT: a checkpoint's weights as a weight file."""
    from ..registration.registrar import WeightsError
    from ..train import TrainError, export_weights

    ckpt, out = args.export
    if not os.path.isfile(ckpt):
        raise CliError(f"checkpoint not found: {ckpt}")
    try:
        path = export_weights(ckpt, out, args.export_dtype)
    except (TrainError, WeightsError) as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"cannot write {out}: {exc.strerror or exc}") from None
    print(f"wrote {path} ({os.path.getsize(path) / 2 ** 20:.1f} MB, {args.export_dtype} "
          f"parameters) from {ckpt}")
    return 0


def _data_root(args: argparse.Namespace) -> None:
    """--root and --out given; a single recording (a bag, a PCD folder) becomes a KITTI-layout
    sequence trained on without validation (``args.root``, ``train_seqs``, ``val_seqs``)."""
    if not args.root:
        raise CliError("--root is required (or --export CKPT OUT)")
    if not args.out:
        raise CliError("--out RUN_DIR is required")
    if not os.path.exists(args.root):
        raise CliError(f"dataset root not found: {args.root}")
    from ..data.inputs import as_kitti
    try:
        root, seq0 = as_kitti(args.root, None)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if seq0 is not None:
        print(f"{args.root}: converted to {root} (sequence {seq0}); training on it without "
              "validation (one recording: a KITTI root with separate sequences validates)")
        args.root, args.train_seqs, args.val_seqs = root, [seq0], []


def _augmentation(args: argparse.Namespace):
    """The paper's augmentation, with --aug-yaw / --aug-tilt in place of its angles."""
    from ..protocol import PAPER_AUGMENTATION

    aug = PAPER_AUGMENTATION
    for name, v in (("--aug-yaw", args.aug_yaw), ("--aug-tilt", args.aug_tilt)):
        if v is not None and not 0 <= v <= 180:
            raise CliError(f"{name} must be in [0, 180] degrees, got {v}")
    if args.aug_yaw is not None:
        aug = dataclasses.replace(aug, yaw_deg=args.aug_yaw)
    if args.aug_tilt is not None:
        aug = dataclasses.replace(aug, pitch_deg=args.aug_tilt, roll_deg=args.aug_tilt)
    return aug


def _train_config(args: argparse.Namespace):
    """The command line -> TrainConfig (which validates every option in one place)."""
    from ..odometry.heading import parse_heading
    from ..train import TrainConfig

    _data_root(args)
    time_limit = parse_duration(args.time_limit) if args.time_limit is not None else None
    sensor, exact, seq_sensors = _sensor(args)
    aug = _augmentation(args)
    try:
        heading = parse_heading(args.heading)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    return TrainConfig(
        root=args.root, out=args.out, train_seqs=args.train_seqs, val_seqs=args.val_seqs,
        heading=heading,
        gaps=args.gaps, val_gaps=args.val_gaps, augment=not args.no_augment, augmentation=aug,
        epochs=args.epochs, max_steps=args.max_steps, batch_size=args.batch_size, lr=args.lr,
        betas=tuple(args.betas), weight_decay=args.weight_decay, lr_decay=args.lr_decay,
        lr_step_epochs=args.lr_step_epochs, lr_floor=args.lr_floor,
        warmup_steps=args.warmup_steps, clip_grad=args.clip_grad, val_every=args.val_every,
        val_pairs=args.val_pairs or None, save_every=args.save_every, log_every=args.log_every,
        workers=args.workers, project_in_workers=not args.project_on_device, device=args.device,
        amp=args.amp, amp_dtype=args.amp_dtype, threads=args.threads, seed=args.seed,
        resume=args.resume, init=args.init, sensor=sensor, sensor_exact=exact,
        seq_sensors=seq_sensors, dropout=args.dropout,
        pose_solver=args.pose_solver, corr_loss_weight=args.corr_loss, l2sp=args.l2sp,
        distill=args.distill,
        time_limit_s=time_limit, progress=not args.quiet, pseudo_labels=args.pseudo_labels,
        teacher=args.teacher)
