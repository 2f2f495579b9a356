"""``regformer bag2kitti BAG OUT_ROOT``: write a bag's PointCloud2 scans as a KITTI-layout
sequence, the way in for training and evaluation on a recording.

Writes OUT_ROOT/sequences/XX/{velodyne/NNNNNN.bin, times.txt (seconds from the first scan),
calib.txt (Tr = identity: the sequence's frame is the LiDAR's)} and, where the bag has
nav_msgs/Odometry ground truth with the scans' stamps (and ``--no-poses`` is not given),
OUT_ROOT/poses/XX.txt re-based at the first scan. Without poses, ``regformer train
--pseudo-labels`` adapts the network to the recording (self-supervised).

Skipped with a warning: clouds that fail to decode, clouds of fewer than --min-points finite
points, and clouds whose stamp is not later than the previous one.

    regformer bag2kitti my_drive_bag /data/my_drive --seq 00
    regformer train --root /data/my_drive --train-seqs 00 --val-seqs --pseudo-labels ...
"""
from __future__ import annotations

import argparse
import sys
import warnings

from .main import CliError, prepare_sequence_dir


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("bag", metavar="BAG", help="rosbag2 bag folder")
    p.add_argument("out_root", metavar="OUT_ROOT", help="KITTI-layout root to write into")
    p.add_argument("--seq", default="00", help="sequence id to write (default: 00)")
    p.add_argument("--topic", default="/points", help="PointCloud2 topic (default: /points)")
    p.add_argument("--gt-topic", default="/ground_truth",
                   help="nav_msgs/Odometry ground truth, written as poses/XX.txt where every "
                        "scan has one with its stamp (default: /ground_truth)")
    p.add_argument("--no-poses", action="store_true",
                   help="write no poses even if the bag has ground truth (an unlabelled "
                        "recording, for --pseudo-labels)")
    p.add_argument("--min-points", type=int, default=100,
                   help="skip clouds with fewer finite points (default: %(default)s)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the scans of an existing sequence")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from ..data import bag as bagio
    from ..data.simulate import normalize_seq

    try:
        seq = normalize_seq(args.seq)
        topics = bagio.bag_topics(args.bag)
    except (ValueError, bagio.BagError) as exc:
        raise CliError(str(exc)) from None
    if args.topic not in topics:
        raise CliError(f"topic {args.topic} not in the bag; topics: {', '.join(sorted(topics))}")
    seq_dir, vel, pose_file = prepare_sequence_dir(args.out_root, seq, args.overwrite)
    stamps, skipped = _write_scans(args, vel, topics[args.topic].count, seq)
    if len(stamps) < 2:
        raise CliError(f"fewer than 2 usable scans in {args.topic} ({len(stamps)}; "
                       f"{skipped} skipped)")
    note = _write_sequence_files(args, seq_dir, pose_file, stamps, topics)
    print(f"wrote {len(stamps)} scans to {seq_dir} ({skipped} skipped); {note}")
    return 0


def _write_scans(args: argparse.Namespace, vel, count: int, seq: str):
    """The topic's clouds as velodyne/NNNNNN.bin, skipping (with a warning) clouds of too few
    points, stamps not later than the last, and the rest of a truncated bag -> (stamps of the
    written scans, ns; number skipped)."""
    from tqdm import tqdm

    from ..data import bag as bagio
    from ..data.kitti import write_scan
    from ..fileio import atomic_write

    stamps, skipped = [], 0
    bar = tqdm(total=count, desc=f"bag2kitti {seq}", unit="scan", disable=args.no_progress)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", bagio.BagWarning)
            for stamp, _frame, pts in bagio.iter_bag_clouds(args.bag, args.topic):
                bar.update(1)
                if len(pts) < args.min_points:
                    skipped += 1
                    tqdm.write(f"WARNING: cloud at {stamp} ns skipped: {len(pts)} finite points "
                               f"(< --min-points {args.min_points})")
                    continue
                if stamps and stamp <= stamps[-1]:
                    skipped += 1
                    tqdm.write(f"WARNING: cloud at {stamp} ns skipped: not later than the "
                               f"previous scan ({stamps[-1]} ns)")
                    continue
                with atomic_write(vel / f"{len(stamps):06d}.bin") as tmp:
                    write_scan(tmp, pts)
                stamps.append(stamp)
        for w in caught:
            skipped += 1 if "skipped" in str(w.message) else 0
            print(f"WARNING: {w.message}", file=sys.stderr)
    except bagio.BagError as exc:
        if not stamps:
            raise CliError(str(exc)) from None
        print(f"WARNING: the bag ends early ({exc}); keeping the {len(stamps)} scans read",
              file=sys.stderr)
    finally:
        bar.close()
    return stamps, skipped


def _write_sequence_files(args: argparse.Namespace, seq_dir, pose_file, stamps, topics) -> str:
    """calib.txt (identity), times.txt, and poses/XX.txt where every scan has a ground-truth
    message with its stamp -> what was written about poses, for the summary line."""
    import numpy as np

    from ..data import bag as bagio
    from ..data.kitti import write_calib, write_poses
    from ..geometry import invert_transform

    st = np.asarray(stamps, dtype=np.int64)
    write_calib(seq_dir / "calib.txt", np.eye(4))
    (seq_dir / "times.txt").write_text("".join(f"{(s - st[0]) * 1e-9:.9e}\n" for s in st))
    if args.no_poses or args.gt_topic not in topics:
        return "no poses (unlabelled)"
    gt_stamps, gt_poses = bagio.read_bag_odometry(args.bag, args.gt_topic)
    pos, ok = bagio.match_stamps(gt_stamps, st)
    if not ok.all():
        return (f"no poses: {int((~ok).sum())} scans have no {args.gt_topic} message "
                "with their stamp")
    P = gt_poses[pos]
    P = invert_transform(P[0]) @ P
    P[0] = np.eye(4)
    write_poses(pose_file, P)
    return f"poses from {args.gt_topic}"
