"""``regformer kitti2bag ROOT XX OUT_BAG``: convert a KITTI odometry sequence to a rosbag2 bag.

Writes sensor_msgs/msg/PointCloud2 scans (x, y, z, intensity float32) stamped from times.txt
and, where ``ROOT/poses/XX.txt`` exists, nav_msgs/msg/Odometry ground truth in the LiDAR frame.
"""
from __future__ import annotations

import argparse
import sys
import time

from .main import CliError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("root", metavar="ROOT", help="KITTI odometry root (holds sequences/ and poses/)")
    p.add_argument("seq", metavar="XX", help="sequence id, e.g. 00")
    p.add_argument("out", metavar="OUT_BAG", help="rosbag2 directory to create (must not exist)")
    p.add_argument("--storage", choices=("mcap", "sqlite3"), default="mcap",
                   help="storage plugin (default: mcap)")
    p.add_argument("--start", type=int, default=0, help="first frame (default: 0)")
    p.add_argument("--stop", type=int, default=None,
                   help="one past the last frame (default: the end of the sequence)")
    p.add_argument("--frame-id", default="velodyne",
                   help="header.frame_id of the clouds and child_frame_id of the ground truth "
                        "(default: velodyne)")
    p.add_argument("--odom-frame", default="odom",
                   help="header.frame_id of the ground-truth odometry (default: odom)")
    p.add_argument("--topic", default="/points", help="PointCloud2 topic (default: /points)")
    p.add_argument("--gt-topic", default="/ground_truth",
                   help="nav_msgs/Odometry ground-truth topic; '' for none (default: /ground_truth)")
    p.add_argument("--base-epoch-ns", type=int, default=0,
                   help="added to every times.txt stamp, nanoseconds (default: 0)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from ..data.bag import BagError, write_kitti_bag
    from ..data.kitti import KittiFormatError, KittiSequence

    try:
        seq = KittiSequence(args.root, args.seq)
    except KittiFormatError as exc:
        raise CliError(f"cannot open sequence {args.seq} under {args.root}: {exc}") from None
    t0 = time.perf_counter()
    try:
        info = write_kitti_bag(
            seq, args.out, points_topic=args.topic, gt_topic=args.gt_topic or None,
            frame_id=args.frame_id, odom_frame=args.odom_frame, storage=args.storage,
            start=args.start, stop=args.stop, base_epoch_ns=args.base_epoch_ns,
            progress=not args.no_progress)
    except (BagError, KittiFormatError, ValueError) as exc:
        raise CliError(str(exc)) from None
    dt = time.perf_counter() - t0
    gt = (f", {info['gt_messages']} ground-truth poses on {info['gt_topic']}"
          if info["gt_messages"] else ", no ground truth")
    print(f"wrote {info['path']} ({info['storage']}): {info['frames']} scans on "
          f"{info['points_topic']}{gt} in {dt:.1f} s "
          f"({1e3 * dt / max(info['frames'], 1):.1f} ms/scan)", file=sys.stdout)
    return 0
