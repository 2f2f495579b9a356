#!/usr/bin/env python3
"""Soak the registration node: a drive published back and forth at 10 Hz over DDS.

The node runs in its own process with default settings (shipped weights, refinement on,
reliable input for bag-like replays). This process publishes the scans of a simulated
sequence (``--frames``, seed ``--sim-seed``) or of a real one (``--kitti``) forwards, then
backwards, and so on, with stamps
that keep increasing at ``--rate`` Hz, for ``--duration`` seconds. Every ``--sample`` seconds
it records the node's RSS and CPU (from /proc), the end-to-end latency percentiles (cloud
published -> its odometry received, over the window), and the node's own counters from
``regformer/diagnostics`` (received, processed, dropped, rejected), the last scan's time per
stage, and the CPU of each of the node's threads. Writes a JSON summary and a PNG of those
curves.

    .venv/bin/python benchmarks/soak.py --duration 1800 \
        --dds-profile config/fastdds_large_data.xml --out docs/reliability/soak_30min_shm

Without ``--dds-profile`` Fast DDS's default transports fragment every 2 MB cloud, and after
a few minutes the clouds reach the node in bunches (docs/reliability/README.md, "Large clouds need
a Fast DDS profile").

Checks (printed): RSS growth after the first minute, p99 / p50 latency, crashes (node alive, no
Traceback), garbage poses (non-finite, a jump larger than 10x the sequence's largest step, or
a published step off the ground truth of the two scans it connects by > 2 m or > 5 deg).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from _node_process import (cpu_s, rss_mb, rss_tree_mb, start_node,  # noqa: E402
                           stop_node, thread_cpu_s)

NS = 1_000_000_000


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--duration", type=float, default=600.0, help="seconds (reference: 1800)")
    p.add_argument("--rate", type=float, default=10.0, help="publish rate, Hz")
    p.add_argument("--frames", type=int, default=300, help="scans in the simulated sequence")
    p.add_argument("--sim-seed", type=int, default=9401)
    p.add_argument("--kitti", metavar="ROOT[:SEQ]",
                   help="real scans instead: a KITTI-layout sequence (with poses), played "
                        "forwards then backwards, e.g. .cache/real/kitti_raw")
    p.add_argument("--sample", type=float, default=10.0, help="seconds per sample window")
    p.add_argument("--out", default="soak_out", help="output folder (soak.json, soak.png, "
                                                     "node.log)")
    p.add_argument("--qos", choices=("reliable", "best_effort"), default="reliable",
                   help="input QoS of the published clouds and the node's subscription")
    p.add_argument("--pub-depth", type=int, default=50, help="publisher history depth")
    p.add_argument("--dds-profile", metavar="XML",
                   help="Fast DDS profile for the node and this process "
                        "(FASTRTPS_DEFAULT_PROFILES_FILE), e.g. config/fastdds_large_data.xml")
    p.add_argument("--profile", action="store_true",
                   help="run the node under benchmarks/_stack_sampler.py: OUT/profile.json "
                        "says where each of its threads spends its time, per minute")
    p.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                   help="extra node parameter (repeatable)")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.dds_profile:
        xml = Path(args.dds_profile).resolve()
        if not xml.is_file():
            p.error(f"--dds-profile: no such file {xml}")
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(xml)

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2
    from tqdm import tqdm

    from regformer_ros.data.simulate import SimConfig, Simulator
    from regformer_ros.ros.msgconv import pose_msg_to_matrix, stamp_to_ns
    from regformer_ros.ros.pointcloud2 import encode

    if args.kitti:
        from regformer_ros.data.kitti import KittiSequence
        root, _, sq = args.kitti.rpartition(":") if ":" in args.kitti else (args.kitti, "", "00")
        seq = KittiSequence(root, sq or "00")
        print(f"reading {len(seq)} real scans of {args.kitti} ...", flush=True)
        scans = [seq.scan(i)[:, :3].copy() for i in range(len(seq))]
        poses_ref = seq.poses_lidar

        def pair_gt(a, b):
            return np.linalg.inv(poses_ref[a]) @ poses_ref[b]
    else:
        print(f"simulating {args.frames} scans (seed {args.sim_seed}) ...", flush=True)
        sim = Simulator(SimConfig(seed=args.sim_seed, frames=args.frames))
        scans = [sim.scan(i)[:, :3].copy() for i in range(args.frames)]
        poses_ref, pair_gt = sim.poses_lidar, sim.pair_gt
    max_step = float(np.linalg.norm(np.diff(poses_ref[:, :3, 3], axis=0), axis=1).max())

    node, log = start_node(out / "node.log", [f"qos_reliability:={args.qos}",
                                              "stats_interval:=2.0"] + list(args.param),
                           profile=str(out / "profile.json") if args.profile else None)
    rclpy.init()
    peer = rclpy.create_node("regformer_soak")
    qos = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
    pub = peer.create_publisher(PointCloud2, "points", QoSProfile(
        depth=args.pub_depth, reliability=(ReliabilityPolicy.RELIABLE if args.qos == "reliable"
                                           else ReliabilityPolicy.BEST_EFFORT)))
    sent, arrivals, poses, diag, frame_of = {}, [], [], {}, {}

    traces = []

    def on_odom(m):
        s = stamp_to_ns(m.header.stamp)
        arrivals.append((s, time.monotonic()))
        poses.append(pose_msg_to_matrix(m.pose.pose))
        traces.append(float(np.trace(np.array(m.pose.covariance).reshape(6, 6))))

    def on_diag(m):
        diag.update({kv.key: kv.value for kv in m.status[0].values})

    peer.create_subscription(Odometry, "regformer/odometry", on_odom, qos)
    peer.create_subscription(DiagnosticArray, "regformer/diagnostics", on_diag, qos)
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline and not (pub.get_subscription_count() > 0 and diag):
        rclpy.spin_once(peer, timeout_sec=0.05)
    if not diag:
        print(f"the node did not come up; see {out / 'node.log'}")
        return 2

    samples = []
    period = 1.0 / args.rate
    t_start = time.monotonic()
    next_pub, next_sample = t_start, t_start + args.sample
    k, direction, idx = 0, 1, 0
    base = 1_700_000_000 * NS
    rss0, tree0 = rss_mb(node.pid), rss_tree_mb(node.pid)
    cpu_prev, t_prev, n_arr_prev = cpu_s(node.pid), t_start, 0
    threads_prev = thread_cpu_s(node.pid)
    late, own_prev = [], time.process_time()   # publisher: ms behind its schedule; its CPU
    bar = tqdm(total=int(args.duration), unit="s", desc="soak")
    while time.monotonic() - t_start < args.duration and node.poll() is None:
        now = time.monotonic()
        if now >= next_pub:
            s = base + int(k * period * NS)
            pub.publish(encode(scans[idx], "velodyne", s))
            sent[s] = time.monotonic()
            late.append((sent[s] - next_pub) * 1e3)
            frame_of[s] = idx
            k += 1
            if not 0 <= idx + direction < len(scans):
                direction = -direction
            idx += direction
            next_pub += period
        if now >= next_sample:
            window = arrivals[n_arr_prev:]
            lat = np.array([(t - sent[s]) * 1e3 for s, t in window if s in sent])
            cpu = cpu_s(node.pid)
            threads = thread_cpu_s(node.pid)
            busy = {k2: 100 * (v - threads_prev.get(k2, 0.0)) / max(now - t_prev, 1e-9)
                    for k2, v in threads.items()}
            threads_prev = threads
            samples.append({
                "t_s": now - t_start, "rss_mb": rss_mb(node.pid),
                # the node with the network lane's process
                "rss_tree_mb": rss_tree_mb(node.pid),
                "cpu_pct": 100 * (cpu - cpu_prev) / max(now - t_prev, 1e-9),
                "sent": k, "odometry": len(arrivals),
                "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
                "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
                **{key: int(diag.get(key, -1)) for key in
                   ("received", "processed", "dropped", "rejected", "rejected_verification",
                    "pairs_offered", "pairs_answered", "pairs_published")},
                # the node's last scan per stage, and its busiest threads (% of one core)
                "stages_ms": {key[5:-3]: float(v) for key, v in diag.items()
                              if key.startswith("last_") and key.endswith("_ms")},
                # the publisher (this process): how late it published, its own CPU
                "publish_late_ms_p50": float(np.percentile(late, 50)) if late else None,
                "publish_late_ms_p99": float(np.percentile(late, 99)) if late else None,
                "publisher_cpu_pct": 100 * (time.process_time() - own_prev) / max(
                    now - t_prev, 1e-9),
                "threads_pct": dict(sorted(((k2, round(v, 1)) for k2, v in busy.items()
                                           if v >= 1.0), key=lambda kv: -kv[1]))})
            cpu_prev, t_prev, n_arr_prev = cpu, now, len(arrivals)
            late, own_prev = [], time.process_time()
            next_sample += args.sample
            bar.update(int(args.sample))
        rclpy.spin_once(peer, timeout_sec=max(0.0, min(next_pub, next_sample)
                                              - time.monotonic()))
    bar.close()
    end = time.monotonic() + 3
    while time.monotonic() < end:
        rclpy.spin_once(peer, timeout_sec=0.05)
    alive = stop_node(node, log)
    text = (out / "node.log").read_text()

    P = np.stack(poses) if poses else np.zeros((0, 4, 4))
    steps = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1) if len(P) > 1 else np.zeros(0)
    after = [x for x in samples if x["t_s"] >= 60.0] or samples
    lat_all = np.array([(t - sent[s]) * 1e3 for s, t in arrivals if s in sent])
    # each published step against the ground truth of the two scans it connects
    from regformer_ros.geometry import invert_transform
    from regformer_ros.metrics import rre_deg, rte
    # A rejected pair's odometry is a prediction whose covariance is >= 100x the last
    # verified scan's (and grows through an outage): classify each message against the last
    # one classified verified, not against its neighbour (two predictions in a row differ
    # by less than 100x and are still no estimate).
    from node_rate import verified_flags        # one rule for both benchmarks
    verified = verified_flags(traces)
    step_err, inflated = [], 0
    for k2 in range(1, len(arrivals)):
        a, b = frame_of.get(arrivals[k2 - 1][0]), frame_of.get(arrivals[k2][0])
        if a is None or b is None:
            continue
        if not (verified[k2] and verified[k2 - 1]):
            inflated += 1   # a verification reject's prediction (or the step out of one)
            continue
        T_est = invert_transform(P[k2 - 1]) @ P[k2]
        T_gt = pair_gt(a, b)
        step_err.append((float(rte(T_est, T_gt)), float(rre_deg(T_est, T_gt)), a, b))
    bad_steps = [e for e in step_err if e[0] > 2.0 or e[1] > 5.0]
    res = {
        "duration_s": args.duration, "rate_hz": args.rate, "qos": args.qos,
        "pub_depth": args.pub_depth, "params": list(args.param),
        "dds_profile": args.dds_profile, "sent": k,
        "odometry": len(arrivals), "processed_fraction": len(arrivals) / max(k, 1),
        "rss_mb_start": rss0, "rss_mb_after_1min": after[0]["rss_mb"] if after else None,
        "rss_mb_end": samples[-1]["rss_mb"] if samples else None,
        "rss_growth_after_1min_pct": (100 * (samples[-1]["rss_mb"] / after[0]["rss_mb"] - 1)
                                      if after else None),
        "rss_tree_mb_start": tree0,
        "rss_tree_mb_after_1min": after[0]["rss_tree_mb"] if after else None,
        "rss_tree_mb_end": samples[-1]["rss_tree_mb"] if samples else None,
        "rss_tree_growth_after_1min_pct": (
            100 * (samples[-1]["rss_tree_mb"] / after[0]["rss_tree_mb"] - 1) if after else None),
        "dropped_by_tracking": int(diag.get("dropped", -1)),
        "pairs_offered": int(diag.get("pairs_offered", -1)),
        "pairs_answered": int(diag.get("pairs_answered", -1)),
        "latency_p50_ms": float(np.percentile(lat_all, 50)) if len(lat_all) else None,
        "latency_p99_ms": float(np.percentile(lat_all, 99)) if len(lat_all) else None,
        "crashes": int((not alive) or "Traceback" in text),
        "non_finite_poses": int((~np.isfinite(P)).any(axis=(1, 2)).sum()) if len(P) else 0,
        # with drops a published step spans several scans: allow for the largest gap
        "jumps_over_limit": int((steps > 10 * max_step).sum()),
        "max_published_step_m": float(steps.max()) if len(steps) else 0.0,
        # consecutive published poses vs ground truth (RTE > 2 m or RRE > 5 deg = garbage)
        "published_steps_checked": len(step_err),
        "garbage_steps": len(bad_steps), "garbage_step_examples": bad_steps[:10],
        "steps_with_an_inflated_prediction": inflated,
        "step_rte_p99_m": float(np.percentile([e[0] for e in step_err], 99))
        if step_err else None,
        "final_diagnostics": diag, "samples": samples,
    }
    res["p99_over_p50"] = (res["latency_p99_ms"] / res["latency_p50_ms"]
                           if res["latency_p50_ms"] else None)
    (out / "soak.json").write_text(json.dumps(res, indent=2))
    _plot(samples, out / "soak.png", args)
    short = {k2: v for k2, v in res.items() if k2 not in ("samples", "final_diagnostics")}
    print(json.dumps(short, indent=2))
    print(f"wrote {out / 'soak.json'}, {out / 'soak.png'}, {out / 'node.log'}")
    peer.destroy_node()
    rclpy.try_shutdown()
    return 0


def _plot(samples, path, args) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from regformer_ros.metrics import save_figure

    if not samples:
        return
    t = np.array([x["t_s"] for x in samples]) / 60.0
    fig, ax = plt.subplots(2, 2, figsize=(11, 7), constrained_layout=True)
    ax[0, 0].plot(t, [x["rss_mb"] for x in samples], label="node")
    ax[0, 0].plot(t, [x.get("rss_tree_mb", np.nan) for x in samples],
                  label="node + network lane")
    ax[0, 0].set_ylabel("RSS (MB)")
    ax[0, 0].legend()
    ax[0, 1].plot(t, [x["latency_p50_ms"] or np.nan for x in samples], label="p50")
    ax[0, 1].plot(t, [x["latency_p99_ms"] or np.nan for x in samples], label="p99")
    ax[0, 1].set_ylabel("latency, published -> odometry (ms)")
    ax[0, 1].legend()
    ax[1, 0].plot(t, [x["processed"] for x in samples], label="processed")
    ax[1, 0].plot(t, [x["dropped"] for x in samples], label="dropped")
    ax[1, 0].plot(t, [x["rejected"] for x in samples], label="rejected")
    ax[1, 0].set_ylabel("scans (cumulative)")
    ax[1, 0].legend()
    ax[1, 1].plot(t, [x["cpu_pct"] for x in samples])
    ax[1, 1].set_ylabel("node CPU (% of one core)")
    for a in ax.ravel():
        a.set_xlabel("minutes")
        a.grid(True, alpha=0.3)
    fig.suptitle(f"registration_node soak at {args.rate:g} Hz, {args.duration / 60:.0f} min")
    save_figure(fig, path)


if __name__ == "__main__":
    sys.exit(main())
