"""Odometry over a whole recording, without the middleware: what ``regformer run`` and the
pseudo labels of ``regformer train --pseudo-labels`` drive (KISS-ICP keeps the same split: an
``OdometryPipeline`` that a thin CLI calls).

``run_odometry(odometry, frames)`` feeds every scan to an ``Odometry`` in order and records,
per admitted scan, the pipeline's pose and the network alone's (its level-0 estimates chained
the same way), and per registered pair both relative poses, the verdict and the time taken.
Malformed scans are skipped and rejected pairs kept (as NaN relative poses), each with its
reason; nothing here prints except the progress bar and one warning line per such scan.
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Iterable, List, Optional, Tuple

import numpy as np

from .odometry import Odometry, ScanRejected

#: One input scan: (frame index in the recording, stamp ns, frame id, (N, 3+) points).
FrameIn = Tuple[int, int, str, np.ndarray]


@dataclass
class RunRecord:
    """What a run over a recording produced.

    Attributes:
        indices: (M,) recording index of each admitted scan.
        stamps: (M,) int64 stamps, ns.
        poses: (M, 4, 4) the pipeline's accumulated LiDAR poses (odom frame).
        net_poses: (M, 4, 4) the network alone's level-0 estimates, chained the same way.
        pairs: (P, 2) recording indices (target, source) of every registered pair.
        rel_est: (P, 4, 4) the pipeline's relative poses, NaN where verification rejected.
        rel_net: (P, 4, 4) the network's level-0 relative poses (NaN where it had none).
        accepted: (P,) bool verdicts.
        reg_ms: (P,) registration time per pair, ms.
        skipped: (recording index, reason) of malformed scans.
        rejected: (recording index, reason) of pairs verification rejected.
        reanchored: how often tracking re-anchored after rejections.
    """

    indices: np.ndarray
    stamps: np.ndarray
    poses: np.ndarray
    net_poses: np.ndarray
    pairs: np.ndarray
    rel_est: np.ndarray
    rel_net: np.ndarray
    accepted: np.ndarray
    reg_ms: np.ndarray
    skipped: List[Tuple[int, str]] = field(default_factory=list)
    rejected: List[Tuple[int, str]] = field(default_factory=list)
    reanchored: int = 0


def run_odometry(odo: Odometry, frames: Iterable[FrameIn], total: Optional[int] = None,
                 progress: bool = True, desc: str = "registering") -> RunRecord:
    """Register every scan of ``frames`` with ``odo``, in order. See the module docstring."""
    from tqdm import tqdm

    idx, stamps, poses, net_poses = [], [], [], []
    pairs, rel_est, rel_net, accepted, reg_ms = [], [], [], [], []
    skipped: List[Tuple[int, str]] = []
    rejected: List[Tuple[int, str]] = []
    nan = np.full((4, 4), np.nan)
    bar = tqdm(total=None if total is None else max(total, 0), desc=desc, unit="scan",
               disable=not progress)
    with warnings.catch_warnings():
        warnings.simplefilter("always")
        for k, stamp, frame_id, pts in frames:
            bar.update(1)
            try:
                step = odo.process(pts, stamp, frame_id)
            except ScanRejected as exc:
                skipped.append((k, str(exc)))
                tqdm.write(f"WARNING: scan {k} skipped: {exc}")
                continue
            if step.heading_note:
                tqdm.write(f"scan {k}: {step.heading_note}")
            idx.append(k)
            stamps.append(stamp)
            poses.append(step.pose_lidar)
            est = step.estimate
            if step.target_index is None:
                net_poses.append(np.eye(4) if not net_poses else net_poses[-1])
            else:
                T_net = est.levels[-1] if est is not None and est.levels is not None else None
                base = net_poses[step.target_index]
                net_poses.append(base @ T_net if T_net is not None else base)
                pairs.append((idx[step.target_index], k))
                rel_est.append(step.relative_lidar if step.accepted else nan)
                rel_net.append(T_net if T_net is not None else nan)
                accepted.append(bool(step.accepted))
                reg_ms.append(step.registration_ms)
                if not step.accepted:
                    rejected.append((k, step.reason))
                    tqdm.write(f"WARNING: scan {k} rejected by verification: {step.reason}")
            bar.set_postfix(ms=f"{step.registration_ms:.0f}", rejected=len(rejected))
    bar.close()

    def stack(a, shape):
        return np.stack(a) if a else np.zeros((0,) + shape)

    return RunRecord(
        indices=np.asarray(idx, dtype=np.int64), stamps=np.asarray(stamps, dtype=np.int64),
        poses=stack(poses, (4, 4)), net_poses=stack(net_poses, (4, 4)),
        pairs=np.asarray(pairs, dtype=np.int64).reshape(-1, 2),
        rel_est=stack(rel_est, (4, 4)), rel_net=stack(rel_net, (4, 4)),
        accepted=np.asarray(accepted, dtype=bool), reg_ms=np.asarray(reg_ms, dtype=np.float64),
        skipped=skipped, rejected=rejected, reanchored=odo.n_reanchored)


def kitti_frames(seq, start: int = 0, stop: Optional[int] = None) -> Iterable[FrameIn]:
    """The scans of a ``KittiSequence`` [start, stop) as run_odometry input (stamps from
    times.txt, frame id "velodyne")."""
    for i in range(start, len(seq) if stop is None else min(stop, len(seq))):
        yield i, int(round(seq.times[i] * 1e9)), "velodyne", seq.scan(i)


def measure_heading(frames: Iterable[FrameIn], refine_config=None, max_scans: int = 80,
                    config=None):
    """The driving direction of a recording's first scans, measured as the node measures it
    (``Odometry(heading="auto")``), with GICP alone (constant-velocity and identity seeds, no
    network: the direction must not depend on the network it is for) -> the
    ``heading.HeadingEstimator`` (``heading_deg`` None when ``max_scans`` did not decide it).
    For the network-alone evaluation, where nothing else verifies motion. Unusable scans are
    skipped."""
    from ..registration.pipeline import RegistrationPipeline
    from ..registration.refine import RefineConfig
    from .heading import HeadingConfig, HeadingEstimator

    pipe = RegistrationPipeline(None, refine="gicp", refine_config=refine_config or RefineConfig(),
                                seeds=("prior", "identity"), odometry="pairs")
    odo = Odometry(pipe, gap=1, heading="off")
    est = HeadingEstimator(config or HeadingConfig())
    for n, (_, stamp, frame_id, pts) in enumerate(frames):
        if n >= max_scans:
            break
        try:
            step = odo.process(pts, stamp, frame_id)
        except ScanRejected:
            continue
        if step.accepted and step.relative_lidar is not None \
                and est.add(step.relative_lidar, 1) is not None:
            break
    return est
