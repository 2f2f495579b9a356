"""``regformer demo``: the whole product end to end on generated data.

1. simulate a short synthetic LiDAR sequence (cached under ``--cache``),
2. convert it to a rosbag2 bag (cached),
3. start ``registration_node`` in its own process (real DDS, reliable input QoS),
4. replay the bag into it at 10 Hz with ``regformer replay``,
5. record what the node publishes (odometry, relative poses, diagnostics) in this process,
6. print, for both lanes, what the node did: the tracking lane's trajectory error against
   ground truth, latency and drops; the network lane's share of the gap pairs, their accuracy
   and lag; and write a trajectory plot (PNG) and the recorded trajectory (TUM) to ``--out``.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from .main import CliError

DEMO_SEED = 4242  # never used by the training data (seeds 1000-1015, 2000-2001, 3000-3002)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..odometry.lanes import NETWORK_MODES
    from ..registration.refine import REFINE_MODES

    p.add_argument("--frames", type=int, default=60, help="scans in the demo sequence (default 60)")
    p.add_argument("--seed", type=int, default=DEMO_SEED, help=f"simulation seed (default {DEMO_SEED})")
    p.add_argument("--gap", type=int, default=1, help="node gap parameter (default 1)")
    p.add_argument("--rate", type=float, default=1.0, help="replay speed; 1.0 = the bag's 10 Hz")
    p.add_argument("--weights", default="default", help="weight file (default: shipped weights)")
    p.add_argument("--device", default="cpu", help="cpu, cuda or auto (default cpu)")
    p.add_argument("--cache", default=".cache/demo", help="where the sequence and bag are cached")
    p.add_argument("--out", default="demo_out", help="output folder (plot, trajectory, summary)")
    p.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: from the pid)")
    p.add_argument("--backend", choices=("aoti", "auto", "eager"), default="aoti",
                   help="the node's network backend: aoti (default) builds the compiled network "
                        "first if it is not built yet (once, about 4 minutes on a fresh 2-core machine), then "
                        "the node uses it; auto: whatever is built; eager: plain PyTorch")
    p.add_argument("--refine", choices=REFINE_MODES, default="gicp",
                   help="node parameter refine (default gicp: network proposes, GICP refines "
                        "and verifies)")
    p.add_argument("--network", choices=NETWORK_MODES, default="realtime",
                   help="node parameter network (default realtime: the network lane in its own "
                        "process on the newest gap pair whenever it is free; every_pair: every "
                        "pair before the next scan; off: tracking alone)")


def _log(msg: str) -> None:
    print(f"[demo] {msg}", flush=True)


def _peak_rss_mb(pid: int) -> float:
    """Peak resident memory (VmHWM) of a running process in MB; NaN where unreadable."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except (OSError, ValueError):
        pass
    return float("nan")


def _prepare_compiled(args) -> None:
    """Build the compiled network for the node's weights and device unless it is built."""
    from ..registration import compiled as aot
    from .main import load_registrar

    reg = load_registrar(args.weights, args.device, backend="eager")
    directory, _ = aot.artifact_dir(reg.model, reg.device)
    if (directory / aot.MANIFEST).is_file():
        _log(f"compiled network: {directory}")
        return
    _log("building the compiled network once (about 4 minutes on a fresh 2-core machine; later runs and "
         "node starts reuse it) ...")
    try:
        aot.build(reg.model, reg.device)
    except aot.CompiledError as exc:   # no C++ compiler, an inductor failure ...
        _log(f"{exc}: the node runs eager PyTorch")


def _prepare_data(args) -> Path:
    from ..data.bag import write_kitti_bag
    from ..data.kitti import KittiSequence
    from ..data.simulate import SimConfig, simulate_sequence

    root = Path(args.cache) / f"sim_seed{args.seed}_n{args.frames}"
    bag = root / "bag"
    if not (root / "poses" / "00.txt").is_file():
        _log(f"simulating {args.frames} scans (seed {args.seed}) into {root} ...")
        simulate_sequence(root, "00", SimConfig(seed=args.seed, frames=args.frames), progress=True,
                          overwrite=True)
    else:
        _log(f"using cached sequence {root}")
    if not (bag / "metadata.yaml").is_file():
        if bag.exists():
            import shutil
            shutil.rmtree(bag)
        _log(f"converting to rosbag2 {bag} ...")
        write_kitti_bag(KittiSequence(root, "00"), bag, progress=True)
    else:
        _log(f"using cached bag {bag}")
    return bag


class _Recorder:
    """Subscribes to the node's outputs and keeps them (runs rclpy in a thread)."""

    def __init__(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from geometry_msgs.msg import PoseWithCovarianceStamped
        from nav_msgs.msg import Odometry, Path
        from rclpy.qos import QoSProfile, ReliabilityPolicy

        self.rclpy = rclpy
        rclpy.init()
        self.node = rclpy.create_node("regformer_demo_recorder")
        qos = QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
        self.odom, self.rel, self.diag, self.pairs = [], [], [], []
        self.node.create_subscription(Odometry, "regformer/odometry", self.odom.append, qos)
        self.node.create_subscription(Path, "regformer/relative_pose_scans", self.pairs.append,
                                      qos)
        self.node.create_subscription(PoseWithCovarianceStamped, "regformer/relative_pose",
                                      self.rel.append, qos)
        self.node.create_subscription(DiagnosticArray, "regformer/diagnostics", self.diag.append, qos)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._spin, daemon=True)
        self._thread.start()

    def _spin(self):
        while not self._stop.is_set() and self.rclpy.ok():
            self.rclpy.spin_once(self.node, timeout_sec=0.1)

    def node_ready(self) -> bool:
        return self.node.count_publishers("regformer/odometry") > 0

    def close(self):
        self._stop.set()
        self._thread.join(timeout=5)
        self.node.destroy_node()
        self.rclpy.try_shutdown()


def _diag_values(msg) -> dict:
    return {kv.key: kv.value for kv in msg.status[0].values} if msg.status else {}


def _network_pairs(rec, gt_stamps, gt_poses) -> dict:
    """The published relative poses (``relative_pose_scans``: both scans named) against the
    ground truth of the two scans each connects -> registration_summary's scalars."""
    import numpy as np

    from ..geometry import invert_transform
    from ..metrics import registration_summary
    from ..ros.msgconv import pose_msg_to_matrix, stamp_to_ns

    by_stamp = {int(s): P for s, P in zip(gt_stamps, gt_poses)}
    est, ref = [], []
    for m in rec.pairs:
        a, b = (stamp_to_ns(p.header.stamp) for p in m.poses)
        if a in by_stamp and b in by_stamp:
            est.append(pose_msg_to_matrix(m.poses[1].pose))
            ref.append(invert_transform(by_stamp[a]) @ by_stamp[b])
    if not est:
        return {"pairs": 0, "rr": float("nan"), "rte_mean": float("nan"),
                "rre_mean": float("nan")}
    s = registration_summary(np.stack(est), np.stack(ref))
    return {k: s[k] for k in ("pairs", "rr", "rte_mean", "rre_mean")}


def run(args) -> int:
    """Data -> the node over DDS fed the bag -> the report (summary.json, plot, printout)."""
    if args.frames < 3 or args.gap < 1 or args.rate <= 0:
        raise CliError("--frames must be >= 3, --gap >= 1 and --rate > 0")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    bag = _prepare_data(args)
    if args.backend == "aoti":
        _prepare_compiled(args)
    rec, run_info = _run_node(args, bag, out)
    summary = _summarize(args, rec, bag, out, run_info)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    _print_report(args, summary, out)
    return 0


def _run_node(args, bag: Path, out: Path):
    """Start registration_node in its own process on a private ROS domain, replay ``bag``
    into it and record what it publishes -> (the recorder, {wall_s, node_startup_s,
    node_peak_rss_mb})."""
    domain = args.domain_id if args.domain_id is not None else 1 + os.getpid() % 100
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "RMW_IMPLEMENTATION",
                                           "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    node_cmd = [sys.executable, "-m", "regformer_ros.ros.node", "--ros-args",
                "-p", f"weights:={args.weights}", "-p", f"device:={args.device}",
                "-p", f"gap:={args.gap}", "-p", f"refine:={args.refine}",
                "-p", f"network:={args.network}",
                "-p", f"backend:={'auto' if args.backend == 'aoti' else args.backend}",
                "-p", "qos_reliability:=reliable",
                "-p", "stats_interval:=2.0", "-p", "path_interval:=0.0"]
    _log(f"starting registration_node (ROS_DOMAIN_ID={domain}): {' '.join(node_cmd[1:])}")
    node_log = open(out / "node.log", "w")
    node = subprocess.Popen(node_cmd, env=env, stdout=node_log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    t_start = time.time()
    rec = _Recorder()
    try:
        deadline = time.time() + 120
        while not rec.node_ready():
            if node.poll() is not None or time.time() > deadline:
                raise CliError(f"the node did not start (see {out / 'node.log'})")
            time.sleep(0.1)
        startup_s = time.time() - t_start
        _log(f"node up in {startup_s:.1f} s; replaying {bag} at {10 * args.rate:.0f} Hz ...")
        t0 = time.time()
        rep = subprocess.run([sys.executable, "-m", "regformer_ros.cli.main", "replay", str(bag),
                              "--topics", "/points", "--rate", str(args.rate), "--reliable",
                              "--wait-for-subscribers", "30", "--start-delay", "1.0", "--quiet"],
                             env=env)
        if rep.returncode != 0:
            raise CliError("replay failed")
        # let the node finish the scan in hand and publish a last diagnostics message
        n_diag = len(rec.diag)
        t_end = time.time() + 6
        while time.time() < t_end and len(rec.diag) < n_diag + 2:
            time.sleep(0.2)
        wall = time.time() - t0
    finally:
        node_rss_mb = _peak_rss_mb(node.pid)
        if node.poll() is None:
            os.killpg(node.pid, signal.SIGINT)
            try:
                node.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(node.pid, signal.SIGKILL)
        node_log.close()
        rec.close()
    return rec, {"wall_s": wall, "node_startup_s": startup_s, "node_peak_rss_mb": node_rss_mb}


def _summarize(args, rec, bag: Path, out: Path, run_info: dict) -> dict:
    """What the node published against the bag's ground truth -> the summary (summary.json);
    writes odometry_tum.txt and trajectory.png."""
    import numpy as np

    from ..data.bag import match_stamps, read_bag_odometry
    from ..geometry import invert_transform
    from ..metrics import ate_rmse, registration_summary, trajectory_plot, write_tum_traj
    from ..ros.msgconv import pose_msg_to_matrix, stamp_to_ns

    if not rec.odom:
        raise CliError(f"the node published no odometry (see {out / 'node.log'})")
    diag = _diag_values(rec.diag[-1]) if rec.diag else {}
    trained = diag.get("trained", "unknown")
    stamps = np.array([stamp_to_ns(m.header.stamp) for m in rec.odom], dtype=np.int64)
    poses = np.stack([pose_msg_to_matrix(m.pose.pose) for m in rec.odom])
    write_tum_traj(out / "odometry_tum.txt", stamps * 1e-9, poses)
    gt_stamps, gt_poses = read_bag_odometry(bag, "/ground_truth")
    idx, ok = match_stamps(gt_stamps, stamps)
    gt = gt_poses[idx[ok]]
    gt = invert_transform(gt[0]) @ gt
    est = invert_transform(poses[ok][0]) @ poses[ok]
    rel_est = np.stack([invert_transform(est[k - 1]) @ est[k] for k in range(1, len(est))])
    rel_gt = np.stack([invert_transform(gt[k - 1]) @ gt[k] for k in range(1, len(gt))])
    pairs = registration_summary(rel_est, rel_gt)
    ate = ate_rmse(gt, est)
    path_len = float(np.linalg.norm(np.diff(gt[:, :3, 3], axis=0), axis=1).sum())
    end_err = float(np.linalg.norm(est[-1, :3, 3] - gt[-1, :3, 3]))
    net_pairs = _network_pairs(rec, gt_stamps, gt_poses)
    trajectory_plot(out / "trajectory.png", gt, est,
                    f"demo: node at {10 * args.rate:.0f} Hz, trained weights: {trained}",
                    axes=(0, 1))
    summary = {
        "scans_in_bag": int(len(gt_stamps)), "odometry_messages": int(len(rec.odom)),
        "relative_pose_messages": int(len(rec.rel)), "gap": args.gap,
        "weights": diag.get("weights"), "trained": trained,
        "node_received": int(diag.get("received", -1)), "node_processed": int(diag.get("processed", -1)),
        "node_dropped": int(diag.get("dropped", -1)), "node_rejected": int(diag.get("rejected", -1)),
        "drop_rate": float(diag.get("drop_rate", "nan")),
        "refine": diag.get("refine", args.refine),
        "pairs_rejected_by_verification": int(diag.get("rejected_verification", -1)),
        "reanchored": int(diag.get("reanchored", -1)),
        "path_length_m": path_len, "ate_rmse_m": ate, "end_point_error_m": end_err,
        "end_point_error_pct": 100 * end_err / max(path_len, 1e-9),
        "consecutive_pairs": pairs["pairs"], "pair_rr": pairs["rr"],
        "pair_rte_mean_m": pairs["rte_mean"], "pair_rre_mean_deg": pairs["rre_mean"],
        **run_info,
        "backend": diag.get("backend"),
        "processed_pct": 100.0 * int(diag.get("processed", 0)) / max(int(diag.get("received", 0)), 1),
        "latency_ms_median": float(diag.get("latency_ms_median_total", "nan")),
        "last_scan_stages_ms": {k[5:]: float(v) for k, v in diag.items()
                                if k.startswith("last_") and k.endswith("_ms")},
        "network": diag.get("network", args.network),
        "pairs_offered": int(diag.get("pairs_offered", 0)),
        "pairs_answered": int(diag.get("pairs_answered", 0)),
        "pairs_published": int(diag.get("pairs_published", 0)),
        "network_pairs": net_pairs,
    }
    summary.update(_window_figures([_diag_values(d) for d in rec.diag]))
    return summary


def _window_figures(diags) -> dict:
    """The node's diagnostics windows -> latency / tracking means and max over the processed
    scans, and each lane's stage medians (its last scan and last pair per report)."""
    import numpy as np

    windows = [w for w in diags if int(w.get("window_processed", 0)) > 0]
    out: dict = {}
    n_win = sum(int(w["window_processed"]) for w in windows)
    if n_win:
        lat = [float(w["latency_ms_mean"]) * int(w["window_processed"]) for w in windows]
        net = [float(w["registration_ms_mean"]) * int(w["window_processed"]) for w in windows]
        out["latency_ms_mean"] = float(np.sum(lat) / n_win)
        out["network_ms_mean"] = float(np.sum(net) / n_win)
        out["latency_ms_max"] = max(float(w.get("latency_ms_max", "nan")) for w in windows)
    stages, lane = {}, {}
    for key in ("queue", "track_preprocess", "track", "map", "scan"):
        v = [float(w[f"last_{key}_ms"]) for w in windows if f"last_{key}_ms" in w]
        if v:
            stages[key] = float(np.median(v))
    for key in ("encoder", "bat_heads", "refine", "lane", "lag"):
        v = [float(w[f"last_pair_{key}_ms"]) for w in windows if f"last_pair_{key}_ms" in w]
        if v:
            lane[key] = float(np.median(v))
    out["stage_ms_median"] = stages
    out["lane_stage_ms_median"] = lane
    return out


def _print_report(args, summary: dict, out: Path) -> None:
    """The demo's printout, from the summary."""
    s = summary
    trained, stages, lane = s["trained"], s["stage_ms_median"], s["lane_stage_ms_median"]
    print()
    print("regformer demo: registration_node over real DDS, fed a generated bag at "
          f"{10 * args.rate:.0f} Hz")
    if trained != "true":
        print("  NOTE: the weights are UNTRAINED (no shipped weights found): the poses are noise; "
              "the demo still shows the whole pipeline working")
    print(f"  weights                 {s['weights']}  (refine {s['refine']}, network "
          f"backend {s['backend']}; node up in {s['node_startup_s']:.1f} s, peak RSS "
          f"{s['node_peak_rss_mb']:.0f} MB)")
    print(f"  scans in bag            {s['scans_in_bag']}")
    print(f"  node: received {s['node_received']}, processed {s['node_processed']}, "
          f"dropped {s['node_dropped']} ({100 * s['drop_rate']:.1f} %), "
          f"rejected {s['node_rejected']}; {s['processed_pct']:.1f} % processed")
    n_rej = s["pairs_rejected_by_verification"]
    print(f"  tracking lane           every scan: {s['node_processed']} verified, {n_rej} "
          f"rejected, re-anchored {s['reanchored']} times")
    if "latency_ms_mean" in s:
        print(f"    latency per scan      {s['latency_ms_median']:.1f} ms median, "
              f"{s['latency_ms_mean']:.1f} ms mean, {s['latency_ms_max']:.0f} ms "
              f"max, receive -> odometry published (tracking {s['network_ms_mean']:.1f} "
              "ms per scan)")
    if stages:
        print("    stages per scan       " + ", ".join(f"{k} {v:.0f}" for k, v in stages.items())
              + " ms (medians of its diagnostics)")
    print(f"    trajectory            path {s['path_length_m']:.1f} m, ATE {s['ate_rmse_m']:.3f} m, "
          f"end-point error {s['end_point_error_m']:.2f} m ({s['end_point_error_pct']:.2f} % of "
          "the path)")
    print(f"    consecutive poses     vs ground truth: RR {100 * s['pair_rr']:.1f} %, "
          f"RTE {s['pair_rte_mean_m']:.3f} m, RRE {s['pair_rre_mean_deg']:.3f} deg "
          "(over successes)")
    if s["network"] != "off":
        np_ = s["network_pairs"]
        print(f"  network lane ({s['network']})   {s['pairs_answered']} of "
              f"{s['pairs_offered']} gap-{args.gap} pairs answered, "
              f"{s['pairs_published']} published as verified relative poses")
        if np_["pairs"]:
            print(f"    published pairs       vs ground truth: RR {100 * np_['rr']:.1f} %, "
                  f"RTE {np_['rte_mean']:.3f} m, RRE {np_['rre_mean']:.3f} deg (over successes)")
        if lane:
            print("    stages per pair       " + ", ".join(f"{k} {v:.0f}" for k, v in lane.items())
                  + " ms (lag: the newer scan's arrival -> its relative pose)")
    print(f"  wrote {out / 'trajectory.png'}, {out / 'odometry_tum.txt'}, {out / 'summary.json'}, "
          f"{out / 'node.log'}")
