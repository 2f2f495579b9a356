#!/usr/bin/env python3
r"""Does the node keep a 10 Hz LiDAR, on real scans, also when the CPU is shared, as well as
KISS-ICP does on the same machine in the same run?

For each input, each load and each round, two fresh nodes in turn, each in its own process
and fed the same scans at ``--rate`` Hz over DDS, reliable QoS, as Velodyne-like 32-byte points
(x y z intensity ring + 3 reserved floats):

- ``regformer``: the registration node (default parameters unless ``--param``);
- ``kiss``: the peer, KISS-ICP inside a minimal rclpy node with the same drop policy
  (``benchmarks/kiss_node.py``; ``--no-peer`` leaves it out).

Meanwhile ``--busy`` other processes each keep one core busy (a plain busy loop, as another
node on a robot would). Printed per run, and written to OUT/node_rate.json:

- odometry: scans that got an ordinary odometry message (verified; an inflated prediction
  after a rejected scan does not count) / scans published;
- latency p50 / p99: cloud published -> its odometry received (ms);
- accuracy: every two consecutive ordinary poses against the reference of the two scans
  they connect: RTE / RRE medians and the share within 0.5 m / 1 deg;
- regformer's network lane: gap pairs with a published relative pose / pairs tracking
  offered, how right they are against the reference (share within 0.5 m / 1 deg, the
  paper's RR), and their lag (the newer scan published -> its relative pose received);
- the node's own stage split: medians of the per-scan stage times it reports in
  ``regformer/diagnostics`` (every 1 s).

Then the ratios of the two nodes in the same round (count difference, latency ratio).

Inputs (``--input NAME=ROOT[:SEQ]``, repeatable; default: every one of these that exists):
  kitti64     ../shared/data/kitti00_frames0-5 (6 real HDL-64E scans, played forwards then
              backwards so that a run lasts ``--scans`` scans)
  kitti_raw   .cache/real/kitti_raw (154 real HDL-64E scans; scripts/real_drives.sh)
  hdl32e      .cache/real/hdl32e (97 real HDL-32E scans; scripts/real_drives.sh)
  sim         a simulated street (seed 9090, generated here: no training or test seed);
              NAME=sim:PRESET the same street seen by a sensor preset, e.g. sim:pandar128
              (Hesai Pandar128, about 230k points per scan)

    .venv/bin/pip install -r benchmarks/requirements.txt     # the peer, once
    .venv/bin/python benchmarks/node_rate.py --input kitti_raw=.cache/real/kitti_raw \
        --busy 0 1 --scans 50 --rounds 2 --out docs/speed/lanes/node_rate
    .venv/bin/python benchmarks/node_rate.py --input kitti_raw=.cache/real/kitti_raw --param gap:=10
    .venv/bin/python benchmarks/node_rate.py --input kitti_raw=.cache/real/kitti_raw \
        --variant tracking2=tracking_threads:=2 --rounds 3     # settings A/B, same peer
"""
from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "benchmarks"))

from _node_process import start_node, start_process, stop_node, thread_cpu_s  # noqa: E402
from regformer_ros.sensors import VELODYNE_FIELDS, laser_elevations_deg, velodyne_points  # noqa: E402

NS = 1_000_000_000
SHARED = REPO.parent / "shared" / "data"
DEFAULT_INPUTS = {
    "kitti64": f"{SHARED / 'kitti00_frames0-5'}:00",
    "kitti_raw": f"{REPO / '.cache/real/kitti_raw'}:00",
    "hdl32e": f"{REPO / '.cache/real/hdl32e'}:00",
    "sim": "sim",
}
#: the node's per-scan stages as its diagnostics name them (``last_<stage>_ms``): the tracking
#: lane's, then the network lane's on its last pair (``last_pair_<stage>_ms``)
STAGES = ("decode", "mount", "clean", "detect", "queue", "deskew", "track_preprocess", "track", "map", "publish",
          "scan")
PAIR_STAGES = ("projection", "encoder", "bat_heads", "refine_preprocess", "refine", "lane")


def load_input(spec: str, n: int):
    """-> (scans [(N, 4) float32], reference poses (M, 4, 4) in the LiDAR frame, frame index
    of each published scan)."""
    if spec == "sim" or spec.startswith("sim:"):
        from regformer_ros.data.simulate import SimConfig, Simulator
        from regformer_ros.protocol import sensor_preset
        kw = {"sensor": sensor_preset(spec[4:])} if spec.startswith("sim:") else {}
        sim = Simulator(SimConfig(seed=9090, frames=n, **kw))
        return [sim.scan(i) for i in range(n)], sim.poses_lidar, list(range(n))
    from regformer_ros.data.kitti import KittiSequence
    root, _, seq = spec.rpartition(":")
    ks = KittiSequence(root, seq or "00")
    m = min(len(ks), n)
    scans = [ks.scan(i) for i in range(m)]
    order, i, d = [], 0, 1
    while len(order) < n:          # short sets: forwards, then backwards, ...
        order.append(i)
        if not 0 <= i + d < m:
            d = -d
        i += d
    return scans, ks.poses_lidar, order


def busy_loops(n: int):
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


#: a prediction's covariance trace is at least that of ``Odometry``'s reject_covariance floor
#: (1, 1, 1, 0.1, 0.1, 0.1): 3.3
PREDICTION_TRACE = 3.0


def verified_flags(traces):
    """Odometry messages' pose-covariance traces, in order -> whether each is a verified pose
    (False: a rejected scan's prediction, whose covariance is >= 100x the last verified one and
    at least the reject floor). The trace alone at 99x the last one is not enough: the first
    tracked scan's covariance is 100x scan 0's (its floor); a covariance that is 0 (a peer that
    publishes none) is always a pose."""
    out, last_ok = [], None
    for tr in traces:
        ok = last_ok is None or tr < PREDICTION_TRACE or tr < 99.0 * last_ok
        out.append(ok)
        if ok:
            last_ok = tr
    return out


def one_run(name: str, spec: str, busy: int, args, out: Path, who: str, tag: str,
            params=()) -> dict:
    """One node (``who``: "kiss", or "regformer" / a variant's name with its ``params``) fed
    one input under one load -> results."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Odometry, Path as PathMsg
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import PointCloud2

    from regformer_ros.geometry import invert_transform
    from regformer_ros.metrics import rre_deg, rte
    from regformer_ros.ros.msgconv import pose_msg_to_matrix, stamp_to_ns
    from regformer_ros.ros.pointcloud2 import encode

    scans, poses_ref, order = load_input(spec, args.scans)
    lasers = (laser_elevations_deg(scans[0]) if args.ring == "laser"
              else np.arange(-25.0, 30.0, 0.42))   # the old bins: round((el + 25) / 0.42)
    msgs_pts = [velodyne_points(s, lasers) for s in scans]
    if who != "kiss":
        node, log = start_node(out / f"{tag}.log", ["qos_reliability:=reliable",
                                                    "stats_interval:=1.0"] + list(params))
        odom_topic = "regformer/odometry"
    else:
        node, log = start_process(out / f"{tag}.log", [
            sys.executable, str(REPO / "benchmarks" / "kiss_node.py"), "--reliable"])
        odom_topic = "kiss/odometry"
    rclpy.init(args=[])   # not this script's argv (its --param items look like remaps)
    peer = rclpy.create_node("regformer_node_rate")
    qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
    pub = peer.create_publisher(PointCloud2, "points", QoSProfile(
        depth=10, reliability=ReliabilityPolicy.RELIABLE))
    sent, arrivals, diags, pairs = {}, [], [], []
    frame_of = {}

    def on_odom(m):
        cov = np.array(m.pose.covariance).reshape(6, 6)
        arrivals.append((stamp_to_ns(m.header.stamp), time.monotonic(),
                         pose_msg_to_matrix(m.pose.pose), float(np.trace(cov))))

    def on_diag(m):
        diags.append({kv.key: kv.value for kv in m.status[0].values})

    def on_pair(m):
        pairs.append((stamp_to_ns(m.poses[0].header.stamp), stamp_to_ns(m.poses[1].header.stamp),
                      time.monotonic(), pose_msg_to_matrix(m.poses[1].pose)))

    peer.create_subscription(Odometry, odom_topic, on_odom, qos)
    peer.create_subscription(DiagnosticArray, "regformer/diagnostics", on_diag, qos)
    peer.create_subscription(PathMsg, "regformer/relative_pose_scans", on_pair, qos)
    deadline = time.monotonic() + 180
    ready = (lambda: pub.get_subscription_count() > 0 and (diags or who == "kiss")
             and peer.count_publishers(odom_topic) > 0)
    while time.monotonic() < deadline and not ready():
        rclpy.spin_once(peer, timeout_sec=0.05)
    if not ready():
        stop_node(node, log)
        peer.destroy_node()
        rclpy.try_shutdown()
        raise RuntimeError(f"the {who} node did not come up; see {out / (tag + '.log')}")
    t_up = time.monotonic() + 1.0          # matching on the node's side
    while time.monotonic() < t_up:
        rclpy.spin_once(peer, timeout_sec=0.05)
    loads = busy_loops(busy)
    time.sleep(1.0 if busy else 0.0)
    n_diag0 = len(diags)
    cpu0, own0 = thread_cpu_s(node.pid), time.process_time()
    period = 1.0 / args.rate
    base = 1_700_000_000 * NS
    t0 = time.monotonic()
    try:
        for k, idx in enumerate(order):
            target = t0 + k * period
            while time.monotonic() < target:
                rclpy.spin_once(peer, timeout_sec=max(0.0, target - time.monotonic()))
            s = base + int(k * period * NS)
            pub.publish(encode(msgs_pts[idx], "velodyne", s, fields=VELODYNE_FIELDS))
            sent[s] = time.monotonic()
            frame_of[s] = idx
        t_pub = time.monotonic() - t0
        cpu1, own1 = thread_cpu_s(node.pid), time.process_time()
        end = time.monotonic() + 3.0
        while time.monotonic() < end:
            rclpy.spin_once(peer, timeout_sec=0.05)
    finally:
        for p in loads:
            p.kill()
            p.wait()
        alive = stop_node(node, log)
        peer.destroy_node()
        rclpy.try_shutdown()

    # ordinary odometry only: an inflated prediction is not a scan with odometry, nor is the
    # step out of it an increment to score
    ordinary = [(s, t, P) for (s, t, P, _), ok in zip(arrivals, verified_flags(
        [tr for *_, tr in arrivals])) if ok]
    lat = np.array([(t - sent[s]) * 1e3 for s, t, _ in ordinary if s in sent])
    err = []
    for (s0, _, P0), (s1, _, P1) in zip(ordinary, ordinary[1:]):
        a, b = frame_of.get(s0), frame_of.get(s1)
        if a is None or b is None or poses_ref is None or a == b:
            continue
        T_est = invert_transform(P0) @ P1
        T_ref = invert_transform(poses_ref[a]) @ poses_ref[b]
        err.append((float(rte(T_est, T_ref)), float(rre_deg(T_est, T_ref))))
    err = np.array(err).reshape(-1, 2)
    pair_err, pair_lag = [], []
    for s_old, s_new, t, T in pairs:
        a, b = frame_of.get(s_old), frame_of.get(s_new)
        if s_new in sent:
            pair_lag.append((t - sent[s_new]) * 1e3)
        if a is None or b is None or poses_ref is None:
            continue
        T_ref = invert_transform(poses_ref[a]) @ poses_ref[b]
        pair_err.append((float(rte(T, T_ref)), float(rre_deg(T, T_ref))))
    pair_err = np.array(pair_err).reshape(-1, 2)
    window = diags[n_diag0:] or diags
    stages, pair_stages = {}, {}
    for st in STAGES:
        v = [float(d[f"last_{st}_ms"]) for d in window if f"last_{st}_ms" in d]
        if v:
            stages[st] = round(float(np.median(v)), 2)
    for st in PAIR_STAGES:
        v = [float(d[f"last_pair_{st}_ms"]) for d in window if f"last_pair_{st}_ms" in d]
        if v:
            pair_stages[st] = round(float(np.median(v)), 2)
    last = diags[-1] if diags else {}
    offered = int(last.get("pairs_offered", 0))
    res = {
        "node": who, "input": name, "spec": spec, "busy_cores": busy, "rate_hz": args.rate,
        "points_per_scan": int(np.median([len(s) for s in scans])),
        "published": len(order), "odometry_messages": len(arrivals),
        "processed": len(ordinary), "processed_pct": 100.0 * len(ordinary) / max(len(order), 1),
        "latency_p50_ms": float(np.percentile(lat, 50)) if len(lat) else None,
        "latency_p99_ms": float(np.percentile(lat, 99)) if len(lat) else None,
        "node_stage_ms": stages, "node_pair_stage_ms": pair_stages,
        "node_dropped": int(last.get("dropped", -1)),
        "node_rejected": int(last.get("rejected", -1)),
        "increments_scored": len(err),
        "rte_median_m": float(np.median(err[:, 0])) if len(err) else None,
        "rre_median_deg": float(np.median(err[:, 1])) if len(err) else None,
        "increments_ok_pct": (100.0 * float(((err[:, 0] < 0.5) & (err[:, 1] < 1.0)).mean())
                              if len(err) else None),
        "pairs_offered": offered, "pairs_published": len(pairs),
        "pairs_published_pct": 100.0 * len(pairs) / offered if offered else None,
        "pairs_ok_pct": (100.0 * float(((pair_err[:, 0] < 0.5) & (pair_err[:, 1] < 1.0)).mean())
                         if len(pair_err) else None),
        "pairs_rr_pct": (100.0 * float(((pair_err[:, 0] < 2.0) & (pair_err[:, 1] < 5.0)).mean())
                         if len(pair_err) else None),
        "pair_rte_median_m": float(np.median(pair_err[:, 0])) if len(pair_err) else None,
        "pair_lag_p50_ms": float(np.percentile(pair_lag, 50)) if pair_lag else None,
        "backend": last.get("backend", ""),
        "node_alive_at_end": alive,
        # while publishing: % of one core per node thread (>= 2 %), and this publisher's own
        "node_threads_pct": dict(sorted(((k, round(100 * (v - cpu0.get(k, 0.0)) / t_pub, 1))
                                         for k, v in cpu1.items()
                                         if 100 * (v - cpu0.get(k, 0.0)) / t_pub >= 2.0),
                                        key=lambda kv: -kv[1])),
        "publisher_cpu_pct": round(100 * (own1 - own0) / t_pub, 1),
        "params": list(params),
    }
    return res


def fmt(r: dict) -> str:
    st, ps = r["node_stage_ms"], r["node_pair_stage_ms"]
    split = " ".join(f"{k} {st[k]:.0f}" for k in ("queue", "track_preprocess", "track", "map")
                     if k in st)
    lat = (f"{r['latency_p50_ms']:5.0f} / {r['latency_p99_ms']:5.0f} ms"
           if r["latency_p50_ms"] is not None else "    - /     - ms")
    acc = (f"RTE {100 * r['rte_median_m']:.1f} cm, {r['increments_ok_pct']:.0f} % ok"
           if r["rte_median_m"] is not None else "no increments")
    line = (f"{r['node']:9s} {r['input']:10s} busy {r['busy_cores']}  "
            f"odometry {r['processed']:3d}/{r['published']:3d}  latency p50/p99 {lat}  {acc}")
    if r["node"] != "kiss":
        pairs = (f"; pairs {r['pairs_published']}/{r['pairs_offered']} "
                 f"({r['pairs_published_pct'] or 0:.0f} %), "
                 + (f"{r['pairs_ok_pct']:.0f} % ok, RR {r['pairs_rr_pct']:.0f} %, "
                    f"lag {r['pair_lag_p50_ms']:.0f} ms" if r["pairs_ok_pct"] is not None
                    else "none scored")
                 + f"; scan [{split}] lane [" + " ".join(f"{k} {ps[k]:.0f}" for k in ps) + "]")
        line += pairs
    return line


def compare(ours: dict, kiss: dict) -> str:
    """One line: our node (or a variant) against the peer of the same round."""
    d = ours["processed"] - kiss["processed"]
    ratio = (ours["latency_p50_ms"] / kiss["latency_p50_ms"]
             if ours["latency_p50_ms"] and kiss["latency_p50_ms"] else float("nan"))
    return (f"{'':9s} {ours['node']} - kiss: odometry {d:+d} of {ours['published']}, latency "
            f"p50 x{ratio:.2f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog=__doc__.split("\n\n", 1)[1])
    p.add_argument("--input", action="append", default=[], metavar="NAME=ROOT[:SEQ]",
                   help="a KITTI-layout sequence (or NAME=sim); default: kitti64, kitti_raw, "
                        "hdl32e (where converted) and sim")
    p.add_argument("--busy", type=int, nargs="+", default=[0, 1, 2],
                   help="cores kept busy by other processes, one run each (default 0 1 2)")
    p.add_argument("--scans", type=int, default=60, help="scans published per run (default 60)")
    p.add_argument("--rate", type=float, default=10.0, help="publish rate, Hz (default 10)")
    p.add_argument("--param", action="append", default=[], metavar="NAME:=VALUE",
                   help="node parameter (repeatable), e.g. --param network:=on_demand")
    p.add_argument("--dds-profile", metavar="XML",
                   help="Fast DDS profile for the node and this process")
    p.add_argument("--out", default="node_rate_out", help="output folder (default %(default)s)")
    p.add_argument("--ring", choices=("laser", "binned"), default="laser",
                   help="the ring field sent: laser (default: each point's laser, as a driver "
                        "writes it) or binned (the elevation in 0.42 deg bins: what this "
                        "benchmark sent until 2026-12-20; the node then saw a custom sensor)")
    p.add_argument("--rounds", type=int, default=1, help="rounds per input and load (default 1)")
    p.add_argument("--no-peer", action="store_true", help="leave the KISS-ICP node out")
    p.add_argument("--variant", action="append", default=[], metavar="NAME=P:=V[,P:=V]",
                   help="also run the node with these parameters in every round, as NAME "
                        "(repeatable; A/B of settings against the same peer)")
    args = p.parse_args(argv)
    if args.scans < 2 or args.rate <= 0 or any(b < 0 for b in args.busy) or args.rounds < 1:
        p.error("--scans >= 2, --rate > 0, --rounds >= 1 and --busy >= 0 are needed")
    if not args.no_peer:
        try:
            import kiss_icp  # noqa: F401
        except ImportError:
            p.error("the peer needs kiss-icp: .venv/bin/pip install -r benchmarks/requirements.txt "
                    "(or --no-peer)")
    if args.dds_profile:
        xml = Path(args.dds_profile).resolve()
        if not xml.is_file():
            p.error(f"--dds-profile: no such file {xml}")
        os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(xml)
    inputs = {}
    for item in args.input:
        name, sep, spec = item.partition("=")
        if not sep:
            p.error(f"--input {item!r}: expected NAME=ROOT[:SEQ] or NAME=sim")
        inputs[name] = spec if spec.startswith("sim") or ":" in spec else f"{spec}:00"
    if not inputs:
        inputs = {k: v for k, v in DEFAULT_INPUTS.items()
                  if v == "sim" or Path(v.rpartition(":")[0]).is_dir()}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    variants = {"regformer": list(args.param)}
    for item in args.variant:
        vname, sep, plist = item.partition("=")
        if not sep or vname in ("kiss", "regformer"):
            p.error(f"--variant {item!r}: expected NAME=PARAM:=VALUE[,PARAM:=VALUE...]")
        # P:=V items split at the commas that start the next NAME:= (values may hold commas)
        variants[vname] = list(args.param) + [x for x in re.split(r",(?=[A-Za-z_]\w*:=)",
                                                                  plist) if x]
    who_all = tuple(variants) + (() if args.no_peer else ("kiss",))
    for name, spec in inputs.items():
        for busy in args.busy:
            for rnd in range(args.rounds):
                # rotate which node goes first: the machine drifts within minutes
                k = rnd % len(who_all)
                order = who_all[k:] + who_all[:k]
                got = {}
                for who in order:
                    r = one_run(name, spec, busy, args, out, who,
                                f"{name}_busy{busy}_r{rnd}_{who}", variants.get(who, ()))
                    r["round"] = rnd
                    got[who] = r
                    results.append(r)
                    print(fmt(r), flush=True)
                    (out / "node_rate.json").write_text(json.dumps(results, indent=2))
                for v in variants:
                    if "kiss" in got:
                        print(compare(got[v], got["kiss"]), flush=True)
                    print(f"{'':9s} {v} node threads (% of a core): " + ", ".join(
                        f"{k} {x:.0f}" for k, x in got[v]["node_threads_pct"].items()),
                        flush=True)
    print(f"wrote {out / 'node_rate.json'} and the node logs beside it")
    return 0


if __name__ == "__main__":
    sys.exit(main())
