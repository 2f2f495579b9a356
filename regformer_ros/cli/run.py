"""``regformer run``: the node's registration and odometry straight over a KITTI sequence or a
rosbag2 bag, without the middleware, at full speed and with no drops.

It uses the same pieces as ``registration_node``: the tracking lane (``odometry.Odometry``) on
every scan and the network lane (``odometry.lanes``) on the gap pairs, by default every pair in
order (``--network every_pair``: deterministic, for evaluation), or in its own process on the
newest pair whenever it is free, as in the node (``--network realtime``). It writes the
tracked trajectory (KITTI: in the dataset's camera frame, so it compares with
``poses/XX.txt``; bag: the LiDAR odom frame, TUM format with stamps), and where ground truth
exists prints the pair metrics of the network lane's pairs and the trajectory error (KITTI
drift over 100-800 m segments, and ATE): for the pipeline (verified pairs, tracked
trajectory) and, side by side, for the network alone (its level-0 estimates of the same pairs,
chained).
"""
from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from .main import CliError, add_pipeline_arguments, load_pipeline
from ..registration.refine import RefineConfig


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..odometry.lanes import NETWORK_MODES

    src = p.add_argument_group("input (one of)")
    src.add_argument("--kitti", metavar="ROOT", help="KITTI-layout dataset root (with --seq)")
    src.add_argument("--seq", help="KITTI sequence id")
    src.add_argument("--bag", help="rosbag2 bag folder")
    src.add_argument("--pcd", metavar="DIR", help="a folder of .pcd scans (natural file order; "
                     "converted once into the cache; reference poses from --poses)")
    src.add_argument("--poses", metavar="FILE",
                     help="with --pcd: reference poses, KITTI rows in the LiDAR frame")
    src.add_argument("--topic", default="/points", help="bag PointCloud2 topic (default /points)")
    src.add_argument("--gt-topic", default="/ground_truth",
                     help="bag ground-truth Odometry topic, used when present (default /ground_truth)")
    p.add_argument("--gap", type=int, default=1, help="pair each scan with the one GAP scans before (default 1)")
    p.add_argument("--start", type=int, default=0, help="first scan index (default 0)")
    p.add_argument("--stop", type=int, default=None, help="stop before this scan index")
    p.add_argument("--weights", default="default", help="weight file (default: shipped weights)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--out", default="traj.txt", help="trajectory file (default traj.txt)")
    p.add_argument("--format", choices=("kitti", "tum"), default=None,
                   help="trajectory format (default: kitti for --kitti, tum for --bag)")
    p.add_argument("--plot", default=None, help="also write a top-down trajectory plot (PNG)")
    p.add_argument("--network", choices=NETWORK_MODES, default="every_pair",
                   help="the network lane: every_pair (default: every gap pair, in order, "
                        "deterministic); realtime (its own process, the newest pair whenever "
                        "it is free, as the node runs it; scans are fed as fast as tracking "
                        "takes them); off (tracking alone)")
    p.add_argument("--lane-threads", type=int, default=1,
                   help="with --network realtime: torch threads of the lane's process "
                        "(default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_pipeline_arguments(p)


def _open_input(args):
    """--kitti / --bag -> (frames, total, ground truth lookup, Tr, trajectory format)."""
    from ..data import bag as bagio
    from ..data.kitti import KittiFormatError, KittiSequence
    from ..odometry.runner import kitti_frames

    if args.kitti:
        if not args.seq:
            raise CliError("--kitti needs --seq")
        try:
            seq = KittiSequence(args.kitti, args.seq)
        except KittiFormatError as exc:
            raise CliError(str(exc)) from None
        total = (len(seq) if args.stop is None else min(args.stop, len(seq))) - args.start
        gt = None if seq.poses_lidar is None else (lambda rec: seq.poses_lidar[rec.indices])
        return kitti_frames(seq, args.start, args.stop), total, gt, seq.Tr, args.format or "kitti"
    try:
        topics = bagio.bag_topics(args.bag)
    except bagio.BagError as exc:
        raise CliError(str(exc)) from None
    if args.topic not in topics:
        raise CliError(f"topic {args.topic} not in bag; topics: {', '.join(sorted(topics))}")
    total = topics[args.topic].count - args.start
    if args.stop is not None:
        total = min(total, args.stop - args.start)

    def frames():
        for k, (stamp, frame_id, pts) in enumerate(bagio.iter_bag_clouds(args.bag, args.topic)):
            if args.stop is not None and k >= args.stop:
                break
            if k >= args.start:
                yield k, stamp, frame_id, pts

    gt = None
    if args.gt_topic in topics:
        gt_stamps, gt_poses = bagio.read_bag_odometry(args.bag, args.gt_topic)

        def gt(rec):
            if not len(gt_stamps):
                return None
            pos, ok = bagio.match_stamps(gt_stamps, rec.stamps)
            if ok.all():
                return gt_poses[pos]
            print(f"note: {int((~ok).sum())} scans have no ground truth with the same stamp; "
                  "trajectory error not computed")
            return None
    return frames(), total, gt, None, args.format or "tum"


def _write_trajectory(args, rec, Tr, fmt) -> None:
    from ..data.kitti import lidar_to_cam_poses
    from ..metrics import write_kitti_traj, write_tum_traj

    out_poses = lidar_to_cam_poses(rec.poses, Tr) if (args.kitti and fmt == "kitti") else rec.poses
    out = Path(args.out)
    if fmt == "kitti":
        write_kitti_traj(out, out_poses)
    else:
        write_tum_traj(out, rec.stamps * 1e-9, out_poses)
    frame_note = "camera frame (compare with poses/%s.txt)" % args.seq if args.kitti and fmt == "kitti" \
        else "LiDAR odom frame"
    print(f"wrote {len(rec.poses)} poses to {out} ({fmt}, {frame_note}); {len(rec.skipped)} scans "
          "skipped")
    return out_poses


def _report(args, pipe, rec, gt, Tr, out_poses, fmt) -> None:
    """Pair metrics and trajectory error (network alone and pipeline) where ground truth
    exists, and the plot."""
    import numpy as np

    from ..data.kitti import lidar_to_cam_poses
    from ..geometry import invert_transform
    from ..metrics import ate_rmse, kitti_drift, registration_summary, trajectory_plot

    def cam(P):
        return lidar_to_cam_poses(P, Tr) if args.kitti else P

    if gt is None:
        if args.plot:
            trajectory_plot(args.plot, None, out_poses, f"regformer run, gap {args.gap}",
                            axes=(0, 2) if args.kitti and fmt == "kitti" else (0, 1))
            print(f"wrote {args.plot}")
        return
    gt = invert_transform(gt[0]) @ gt          # re-based at the first admitted scan
    gt_by_idx = dict(zip(rec.indices.tolist(), gt))
    T_gt = np.stack([invert_transform(gt_by_idx[i]) @ gt_by_idx[j] for i, j in rec.pairs])
    gt_eval = cam(gt)
    # (name, estimated pairs, their ground truth, trajectory or None)
    rows = [("network", rec.rel_net, T_gt, rec.net_poses)] if len(rec.pairs) else []
    if args.network == "realtime":   # the network alone is measured where it answered
        ran = np.isfinite(rec.rel_net).all(axis=(1, 2))
        rows = [("network", rec.rel_net[ran], T_gt[ran], None)] if ran.any() else []
    if pipe.mode == "gicp" and len(rec.pairs):
        rows.append(("pipeline", rec.rel_est, T_gt, None))
    rows.append(("tracking", None, None, rec.poses))
    for name, rel, rel_gt, traj in rows:
        if rel is not None:
            s = registration_summary(rel, rel_gt)
            print(f"{name:>8} pairs: RR {100 * s['rr']:.2f} % ({s['successes']}/{s['pairs']}), "
                  f"RTE {s['rte_mean']:.4f} ± {s['rte_std']:.4f} m, RRE {s['rre_mean']:.4f} ± "
                  f"{s['rre_std']:.4f} deg (over successes"
                  + ("; pairs not published count as failures)" if name == "pipeline"
                     else ")"))
        if traj is None:
            continue
        est_eval = cam(traj)
        d = kitti_drift(gt_eval, est_eval)
        ate = ate_rmse(gt_eval, est_eval)
        if d["valid"]:
            print(f"{name:>8} trajectory: KITTI drift {d['t_err_pct']:.3f} %, "
                  f"{d['r_err_deg_per_100m']:.4f} deg/100m over {d['segments']} segments; "
                  f"ATE {ate:.3f} m; path {d['path_length_m']:.0f} m")
        else:
            print(f"{name:>8} trajectory: ATE {ate:.3f} m over a {d['path_length_m']:.0f} m "
                  f"path (KITTI drift needs >= 100 m: {d['reason']})")
    if args.plot:
        curves = ({"network alone": cam(rec.net_poses)}
                  if args.network == "every_pair" and len(rec.pairs) else {})
        curves[f"tracking ({pipe.odometry_mode})"] = cam(rec.poses)
        trajectory_plot(args.plot, gt_eval, curves,
                        f"regformer run, gap {args.gap}, refine {pipe.mode}",
                        axes=(0, 2) if args.kitti else (0, 1))
        print(f"wrote {args.plot}")


def run(args) -> int:
    import torch

    from ..odometry.odometry import Odometry
    from ..odometry.runner import run_odometry

    _check_input(args)
    if args.threads:
        torch.set_num_threads(args.threads)
    frames, total, gt_of, Tr, fmt = _open_input(args)
    pipe = load_pipeline(args, sample=lambda: _first_scans(args))
    try:
        odo = Odometry(pipe, gap=args.gap, heading=_heading(args, pipe))
    except ValueError as exc:
        raise CliError(str(exc)) from None
    lane = _lane(args, pipe, odo)
    try:
        rec = run_odometry(odo, frames, total, progress=not args.no_progress, lane=lane)
    finally:
        if hasattr(lane, "close"):
            lane.close()
    if len(rec.poses) < 2:
        raise CliError(f"fewer than 2 usable scans ({len(rec.poses)}; {len(rec.skipped)} skipped)")
    out_poses = _write_trajectory(args, rec, Tr, fmt)
    _print_lanes(args, pipe, odo, rec, lane)
    _report(args, pipe, rec, gt_of(rec) if gt_of is not None else None, Tr, out_poses, fmt)
    return 0 if math.isfinite(float(rec.poses.sum())) else 1


def _check_input(args) -> None:
    """Exactly one input; a PCD folder becomes a KITTI-layout sequence (``args.kitti``,
    ``args.seq``); the gap and start are checked."""
    if sum(bool(x) for x in (args.kitti, args.bag, args.pcd)) != 1:
        raise CliError("give exactly one input: --kitti ROOT --seq XX, --bag BAG or --pcd DIR")
    if args.pcd:
        from ..data.inputs import as_kitti
        try:
            args.kitti, args.seq = as_kitti(args.pcd, None, poses=args.poses,
                                            progress=not args.no_progress)
        except ValueError as exc:
            raise CliError(str(exc)) from None
    if args.gap < 1 or args.start < 0:
        raise CliError("--gap must be >= 1 and --start >= 0")


def _first_scans(args) -> list:
    """The first scans of the input, from a fresh reader (the run consumes its own), for
    sensor detection."""
    from itertools import islice

    from ..sensors import DETECT_TRIES
    scans = [pts for _, _, _, pts in islice(_open_input(args)[0], DETECT_TRIES)]
    if not scans:
        raise ValueError("the input holds no scan")
    return scans


def _heading(args, pipe):
    """--heading, except that "auto" with the network alone (which verifies nothing to
    measure the direction from) is measured first with GICP alone, as eval does
    (``odometry.runner.measure_heading``)."""
    if args.heading != "auto" or pipe.mode != "none":
        return args.heading
    from ..odometry.runner import measure_heading
    est = measure_heading(_open_input(args)[0])
    print(f"heading: {est.describe()}", file=sys.stderr)
    return est.heading_deg or 0.0


def _print_lanes(args, pipe, odo, rec, lane) -> None:
    """The pipeline, and what the tracking lane and the network lane did over the run."""
    import numpy as np

    print(f"pipeline: {pipe.describe()}")
    tm = rec.track_ms[1:] if len(rec.track_ms) > 1 else rec.track_ms
    print(f"tracking: {len(rec.poses)} scans, median {np.median(tm):.1f} ms per scan; verified "
          f"{int(rec.verified.sum())}, rejected {len(rec.rejected)} (published as predictions "
          f"with inflated covariance); re-anchored {rec.reanchored} times at a candidate "
          f"anchor, {rec.pair_reanchored} times by a network pair")
    if lane is None:
        return
    ms = rec.reg_ms
    print(f"network lane ({args.network}): {len(rec.pairs)} of {rec.offered} gap-{args.gap} "
          f"pairs answered ({100 * rec.pair_share:.1f} %), median "
          f"{np.median(ms) if len(ms) else float('nan'):.1f} ms per pair; published "
          f"{int(rec.accepted.sum())}, not published {len(rec.pair_rejected)}; "
          f"{odo.n_pairs_inconsistent} verified pairs disagreed with the tracked chain "
          f"beyond the covariances (not published); {odo.n_pairs_from_chain} that the "
          "scans alone could not settle (degenerate, little overlap) published fused with "
          "the chain")


def _lane(args, pipe, odo):
    """The network lane --network asks for (None: off)."""
    from ..odometry.lanes import NetworkLane

    if args.network == "off":
        return None
    if args.network == "every_pair":
        return NetworkLane(pipe)
    from ..odometry.lane_process import LaneError, LaneProcess, LaneSpec

    reg = pipe.registrar
    spec = LaneSpec(weights=str(reg.weights_path) if reg.weights_path else "untrained",
                    device=args.device, sensor=reg.lidar, min_points=pipe.min_points,
                    backend=getattr(args, "backend", "auto"), mount=pipe.mount_rotation,
                    refine=pipe.mode, refine_config=pipe.refine_config or RefineConfig(),
                    torch_threads=args.lane_threads, nice=0)
    lane = LaneProcess(spec, on_result=lambda *a: None)
    try:
        info = lane.wait_ready(600)
    except LaneError as exc:
        lane.close()
        raise CliError(str(exc)) from None
    print(f"network lane: its own process (pid {info['pid']}), {info['torch_threads']} torch "
          f"thread(s), backend {info['backend']}, loaded in {info['load_s']:.1f} s",
          file=sys.stderr)
    return lane
