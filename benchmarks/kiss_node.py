#!/usr/bin/env python3
"""The peer of ``benchmarks/node_rate.py``: KISS-ICP (pip ``kiss-icp``, its default config)
inside a minimal rclpy node with the registration node's drop policy.

It subscribes to ``points`` (sensor_msgs/PointCloud2, QoS as the registration node's:
``--reliable`` or best effort, depth 5), decodes x y z with this package's decoder (as the
registration node does), hands each cloud to a worker thread through a latest-wins slot of
one (a full slot drops the older cloud: ``odometry.slot.LatestSlot``), and the worker runs
``KissICP.register_frame`` and publishes nav_msgs/Odometry on ``kiss/odometry``, stamped with
the cloud's stamp. Nothing else: it is the yardstick of a plain, fast LiDAR odometry node.

    .venv/bin/pip install -r benchmarks/requirements.txt      # kiss-icp (not a dependency)
    .venv/bin/python benchmarks/kiss_node.py --reliable       # Ctrl-C stops it
"""
from __future__ import annotations

import argparse
import sys
import threading
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--reliable", action="store_true",
                   help="reliable input QoS (the benchmark's replay); default best effort")
    p.add_argument("--max-range", type=float, default=100.0,
                   help="KISS-ICP data.max_range, metres (default 100: its own default)")
    p.add_argument("--deskew", action="store_true",
                   help="KISS-ICP's deskewing with the clouds' per-point times (off by default: "
                        "the benchmark's clouds carry none)")
    args = p.parse_args(argv)

    import numpy as np
    import rclpy
    from nav_msgs.msg import Odometry
    from rclpy.node import Node
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from kiss_icp.config import KISSConfig
    from kiss_icp.kiss_icp import KissICP
    from regformer_ros.odometry.slot import LatestSlot
    from regformer_ros.ros.msgconv import set_pose
    from regformer_ros.ros.pointcloud2 import decode

    cfg = KISSConfig()
    cfg.data.max_range = args.max_range
    cfg.data.deskew = args.deskew
    cfg.mapping.voxel_size = cfg.data.max_range / 100.0     # KISS-ICP's own default rule
    kiss = KissICP(cfg)

    rclpy.init(args=[])
    node = Node("kiss_icp_peer")
    slot: LatestSlot = LatestSlot(1)
    pub = node.create_publisher(Odometry, "kiss/odometry", QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE))
    stop = threading.Event()

    def on_cloud(msg: PointCloud2) -> None:
        try:
            xyz = decode(msg, ("x", "y", "z")).astype(np.float64)
        except Exception as exc:  # noqa: BLE001 - a bad cloud is skipped, as the node does
            node.get_logger().warning(f"skipping a cloud: {exc}")
            return
        slot.put((msg.header.stamp, msg.header.frame_id, xyz))

    def work() -> None:
        while not stop.is_set():
            item = slot.get(timeout=0.2)
            if item is None:
                continue
            stamp, frame_id, xyz = item
            kiss.register_frame(xyz, np.zeros(len(xyz)))
            odo = Odometry()
            odo.header.stamp = stamp
            odo.header.frame_id = "odom"
            odo.child_frame_id = frame_id
            set_pose(odo.pose.pose, np.asarray(kiss.last_pose))
            pub.publish(odo)

    node.create_subscription(PointCloud2, "points", on_cloud, QoSProfile(
        depth=5, reliability=(ReliabilityPolicy.RELIABLE if args.reliable
                              else ReliabilityPolicy.BEST_EFFORT)))
    worker = threading.Thread(target=work, name="kiss-worker", daemon=True)
    worker.start()
    node.get_logger().info(f"ready: KISS-ICP {cfg.mapping.voxel_size:g} m voxels, max range "
                           f"{cfg.data.max_range:g} m, deskew {cfg.data.deskew}")
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, Exception):  # noqa: BLE001 - Ctrl-C or an external shutdown
        pass
    finally:
        stop.set()
        slot.close()
        worker.join(2.0)
        node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
