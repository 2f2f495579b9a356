#!/usr/bin/env python3
"""Fuzz the registration node at scale: malformed and adversarial clouds between valid ones.

The node runs in its own process (default settings: shipped weights, refinement on), fed over
real DDS (reliable QoS). In each of ``--cycles`` cycles this process publishes ``--per-cycle``
bad clouds drawn from the kinds below, then one valid scan of a simulated drive (consecutive
scans, 0.1 s apart in stamp time), and waits up to ``--wait`` s for that scan's odometry.

Bad kinds: random field tables, truncated data, huge or zero width/height, wrong point_step /
row_step, missing x/y/z, NaN / Inf points, absurd ranges (1e30 m), tiny and empty clouds,
duplicate and backward stamps (valid points), and *decodable garbage* (random points in a
plausible 40 m box), which reaches the registration pipeline and must end in a reject.

Reports: crashes (the node died or logged a Traceback: must be 0), relative poses published
for bad input (must be 0), ordinary odometry for bad input (covariance not inflated: must be
0), inflated-covariance predictions for bad input (allowed: a verification reject's
published prediction), a bad cloud that became odometry's origin (the very first scan has
nothing to be verified against), and the valid scans' success rate (verified odometry: a
relative pose published for them; an inflated prediction is counted apart, not as a success).

    .venv/bin/python benchmarks/fuzz.py --cycles 100 --per-cycle 100 --json fuzz.json
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from _node_process import start_node, stop_node  # noqa: E402

NS = 1_000_000_000
KINDS = ("random_fields", "truncated", "huge_dims", "zero_dims", "bad_point_step",
         "bad_row_step", "no_xyz", "nan_inf", "absurd_range", "tiny", "empty",
         "duplicate_stamp", "backward_stamp", "garbage_points")


def bad_cloud(kind: str, rng: np.random.Generator, stamp_ns: int, last_valid_ns: int,
              valid_pts: np.ndarray):
    """(message, stamp it carries) of one bad kind."""
    from sensor_msgs.msg import PointField

    from regformer_ros.ros.pointcloud2 import encode

    n = int(rng.integers(50, 3000))
    if kind == "duplicate_stamp":
        return encode(valid_pts, "velodyne", last_valid_ns), last_valid_ns
    if kind == "backward_stamp":
        s = last_valid_ns - int(rng.integers(1, 900_000_000))
        return encode(valid_pts, "velodyne", s), s
    if kind == "garbage_points":
        return encode(rng.uniform(-40, 40, (n * 10, 3)).astype(np.float32), "velodyne",
                      stamp_ns), stamp_ns
    if kind == "nan_inf":
        p = rng.uniform(-40, 40, (n, 3)).astype(np.float32)
        p[rng.random(n) < 0.9] = np.nan
        p[rng.random(n) < 0.5, 1] = np.inf
        return encode(p, "velodyne", stamp_ns), stamp_ns
    if kind == "absurd_range":
        return encode(rng.uniform(-1, 1, (n, 3)).astype(np.float32) * 1e30, "velodyne",
                      stamp_ns), stamp_ns
    if kind == "tiny":
        return encode(valid_pts[: int(rng.integers(1, 50))], "velodyne", stamp_ns), stamp_ns
    if kind == "empty":
        return encode(np.zeros((0, 3), np.float32), "velodyne", stamp_ns), stamp_ns
    m = encode(rng.uniform(-40, 40, (n, 3)).astype(np.float32), "velodyne", stamp_ns)
    if kind == "random_fields":
        k = int(rng.integers(0, 6))
        names = list(rng.choice(["x", "y", "z", "i", "t", "ring", "xx", ""], k))
        m.fields = [PointField(name=str(nm), offset=int(rng.integers(0, 40)),
                               datatype=int(rng.integers(0, 10)), count=int(rng.integers(0, 4)))
                    for nm in names]
        m.point_step = int(rng.integers(0, 64))
        m.row_step = m.point_step * m.width
    elif kind == "truncated":
        m.data = m.data[: int(rng.integers(0, len(m.data)))]
    elif kind == "huge_dims":
        m.width = int(rng.integers(1, 2 ** 31))
        m.height = int(rng.integers(1, 2 ** 16))
    elif kind == "zero_dims":
        m.width = 0 if rng.random() < 0.5 else m.width
        m.height = 0 if m.width else 1
    elif kind == "bad_point_step":
        m.point_step = int(rng.choice([0, 1, 4, 8, 11, 13]))
    elif kind == "bad_row_step":
        m.row_step = int(m.row_step + rng.integers(-100, 100)) & 0x7FFFFFFF
    elif kind == "no_xyz":
        m.fields = [PointField(name=c, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                    for i, c in enumerate("abc")]
    return m, stamp_ns


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--cycles", type=int, default=100, help="valid scans (default 100)")
    p.add_argument("--per-cycle", type=int, default=100, help="bad clouds per cycle (100)")
    p.add_argument("--wait", type=float, default=5.0, help="s to wait for a valid scan")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--sim-seed", type=int, default=9301, help="town of the valid scans")
    p.add_argument("--json", default=None)
    p.add_argument("--log", default="fuzz_node.log", help="the node's log file")
    p.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                   help="extra node parameter (repeatable)")
    args = p.parse_args(argv)

    import rclpy
    from nav_msgs.msg import Path as PathMsg
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.ros.msgconv import stamp_to_ns
    from regformer_ros.ros.pointcloud2 import encode

    rng = np.random.default_rng(args.seed)
    print(f"simulating {args.cycles} valid scans (seed {args.sim_seed}) ...", flush=True)
    sim = Simulator(SimConfig(seed=args.sim_seed, frames=args.cycles))
    valid = [sim.scan(i)[:, :3] for i in range(args.cycles)]

    node, log = start_node(args.log, ["qos_reliability:=reliable", "qos_depth:=50", "warn_throttle:=5.0", "stats_interval:=5.0"]
                           + list(args.param))
    rclpy.init()
    peer = rclpy.create_node("regformer_fuzz")
    qos = QoSProfile(depth=500, reliability=ReliabilityPolicy.RELIABLE)
    pub = peer.create_publisher(PointCloud2, "points", qos)
    odom, predicted, pairs = [], [], []
    peer.create_subscription(Odometry, "regformer/odometry", odom.append, qos)
    peer.create_subscription(Odometry, "regformer/odometry_predicted", predicted.append, qos)
    peer.create_subscription(PathMsg, "regformer/relative_pose_scans", pairs.append, qos)

    def spin(seconds, until=None):
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            rclpy.spin_once(peer, timeout_sec=0.01)
            if until is not None and until():
                return True
        return False

    t0 = time.monotonic()
    ok = spin(90, lambda: pub.get_subscription_count() > 0
              and peer.count_publishers("regformer/odometry") > 0)
    if not ok:
        print("the node did not come up; see", args.log)
        return 2
    spin(1.0)
    base = 1_700_000_000 * NS
    valid_stamps, bad_stamps, counts = [], set(), {k: 0 for k in KINDS}
    last_valid = base
    for c in range(args.cycles):
        for j in range(args.per_cycle):
            kind = KINDS[int(rng.integers(0, len(KINDS)))]
            stamp = base + c * 100_000_000 + 1000 * (j + 1)   # between two valid stamps
            msg, s = bad_cloud(kind, rng, stamp, last_valid, valid[c])
            if kind not in ("duplicate_stamp", "backward_stamp"):
                bad_stamps.add(s)
            counts[kind] += 1
            pub.publish(msg)
            if j % 20 == 0:
                spin(0.005)
        s = base + c * 100_000_000 + 99_000_000
        pub.publish(encode(valid[c], "velodyne", s))
        valid_stamps.append(s)
        last_valid = s
        spin(args.wait, lambda: any(stamp_to_ns(m.header.stamp) == s
                                    for m in odom + predicted))
        if node.poll() is not None:
            break
        if (c + 1) % 10 == 0:
            got = {stamp_to_ns(m.header.stamp) for m in odom}
            print(f"cycle {c + 1}/{args.cycles}: {sum(v in got for v in valid_stamps)} of "
                  f"{len(valid_stamps)} valid scans have verified odometry", flush=True)
    spin(3.0)
    alive = stop_node(node, log)
    text = Path(args.log).read_text()
    # regformer/odometry carries verified scans only; predictions have their own topic
    got_odom = {stamp_to_ns(m.header.stamp) for m in odom}
    got_pred = {stamp_to_ns(m.header.stamp) for m in predicted}
    paired = [{stamp_to_ns(q.header.stamp) for q in m.poses} for m in pairs]
    # a valid scan "has odometry" when tracking verified it (a message on regformer/odometry);
    # a prediction published for it is counted apart, not as a success
    valid_ok = sum(s in got_odom for s in valid_stamps)
    valid_predicted = sum(s in got_pred for s in valid_stamps)
    ok_valid = sorted(s for s in valid_stamps if s in got_odom)
    ordinary, origin = [], []
    for s in sorted(bad_stamps & got_odom):
        if not [v for v in ok_valid if v < s]:
            # odometry's first scan is its origin (identity, nothing to verify it against):
            # a garbage cloud that arrives first becomes the origin until the next scans
            # re-anchor on the valid stream
            origin.append(s)
        else:
            ordinary.append(s)
    res = {
        "bad_clouds": int(sum(counts.values())), "by_kind": counts,
        "valid_scans": len(valid_stamps), "valid_with_odometry": int(valid_ok),
        "valid_success_rate": valid_ok / max(len(valid_stamps), 1),
        "valid_with_inflated_prediction_only": int(valid_predicted),
        "crashes": int((not alive) or ("Traceback" in text)),
        "node_exit_code": node.returncode,
        "relative_poses_from_bad_input": int(sum(bool(st & bad_stamps) for st in paired)),
        "ordinary_odometry_from_bad_input": len(ordinary),
        "origin_from_bad_input": len(origin),
        "inflated_predictions_for_bad_input": len(bad_stamps & got_pred),
        "wall_s": time.monotonic() - t0,
    }
    print(json.dumps(res, indent=2))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    peer.destroy_node()
    rclpy.try_shutdown()
    return 0 if res["crashes"] == 0 and res["relative_poses_from_bad_input"] == 0 \
        and res["ordinary_odometry_from_bad_input"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
