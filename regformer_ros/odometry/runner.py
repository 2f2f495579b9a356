"""Odometry over a whole recording, without the middleware: what ``regformer run`` and the
pseudo labels of ``regformer train --pseudo-labels`` drive (KISS-ICP keeps the same split: an
``OdometryPipeline`` that a thin CLI calls).

``run_odometry(odometry, frames, lane=...)`` feeds every scan to the tracking lane
(``Odometry.process``) in order and its gap pairs to the network lane:

- ``lane`` a ``lanes.NetworkLane`` (``network`` "every_pair", deterministic): every pair,
  right after its scan, before the next one;
- ``lane`` a ``lane_process.LaneProcess`` (``network`` "realtime"): the lane in its own
  process takes the newest pair whenever it is free, as in the node, while the scans are fed
  as fast as tracking takes them; its answers are applied as they come;
- ``lane`` None: tracking alone.

It records, per admitted scan, the tracked pose (re-anchored where a network pair re-anchored
it) and the verdict, and per network pair both relative poses (the pipeline's and the
network's level 0), the verdict and the lane's time. Malformed scans are skipped and rejected
scans and pairs kept, each with its reason; nothing here prints except the progress bar and
one warning line per such scan.
"""
from __future__ import annotations

import queue
import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Dict, Iterable, List, Optional, Tuple

import numpy as np

from .odometry import Odometry, PairJob, ScanRejected

#: One input scan: (frame index in the recording, stamp ns, frame id, (N, 3+) points).
FrameIn = Tuple[int, int, str, np.ndarray]


@dataclass
class RunRecord:
    """What a run over a recording produced.

    Attributes:
        indices: (M,) recording index of each admitted scan.
        stamps: (M,) int64 stamps, ns.
        poses: (M, 4, 4) the tracked LiDAR poses (odom frame, at the stamps).
        verified: (M,) bool: tracking verified the scan (or a network pair re-anchored it).
        tracked_from: (M,) recording index of the scan each was tracked from (-1: none).
        track_ms: (M,) tracking time per scan (preprocessing, alignment, check, map), ms.
        net_poses: (M, 4, 4) the network alone's level-0 estimates of the pairs, chained
            (NaN after a pair the network did not answer, in real-time mode).
        pairs: (P, 2) recording indices (target, source) of every pair the network answered.
        rel_est: (P, 4, 4) the pipeline's relative poses, NaN where not published as verified.
        rel_net: (P, 4, 4) the network's level-0 relative poses (NaN where it had none).
        accepted: (P,) bool: published as verified.
        reg_ms: (P,) the network lane's time per pair, ms.
        offered: pairs the tracking lane handed to the network lane.
        skipped: (recording index, reason) of malformed scans.
        rejected: (recording index, reason) of scans tracking rejected.
        pair_rejected: (recording index of the source, reason) of pairs not published.
        reanchored: how often tracking re-anchored at a candidate anchor.
        pair_reanchored: how often a network pair re-anchored tracking.
    """

    indices: np.ndarray
    stamps: np.ndarray
    poses: np.ndarray
    verified: np.ndarray
    tracked_from: np.ndarray
    track_ms: np.ndarray
    net_poses: np.ndarray
    pairs: np.ndarray
    rel_est: np.ndarray
    rel_net: np.ndarray
    accepted: np.ndarray
    reg_ms: np.ndarray
    offered: int = 0
    skipped: List[Tuple[int, str]] = field(default_factory=list)
    rejected: List[Tuple[int, str]] = field(default_factory=list)
    pair_rejected: List[Tuple[int, str]] = field(default_factory=list)
    reanchored: int = 0
    pair_reanchored: int = 0

    @property
    def pair_share(self) -> float:
        """Pairs the network answered / pairs offered (1 in deterministic mode)."""
        return len(self.pairs) / self.offered if self.offered else 0.0


class _Recorder:
    def __init__(self):
        self.idx: List[int] = []
        self.stamps: List[int] = []
        self.poses: List[np.ndarray] = []
        self.verified: List[bool] = []
        self.tracked_from: List[int] = []
        self.track_ms: List[float] = []
        self.pos_of: Dict[int, int] = {}          # frame index -> row
        self.pairs: List[Tuple[int, int]] = []
        self.rel_est: List[np.ndarray] = []
        self.rel_net: List[np.ndarray] = []
        self.accepted: List[bool] = []
        self.reg_ms: List[float] = []
        self.net_of: Dict[int, np.ndarray] = {}   # frame index -> chained network pose
        self.skipped: List[Tuple[int, str]] = []
        self.rejected: List[Tuple[int, str]] = []
        self.pair_rejected: List[Tuple[int, str]] = []
        self.offered = 0


def run_odometry(odo: Odometry, frames: Iterable[FrameIn], total: Optional[int] = None,
                 progress: bool = True, desc: str = "registering", lane: Any = None,
                 drain_s: float = 30.0) -> RunRecord:
    """Register every scan of ``frames`` with ``odo`` and its gap pairs with ``lane``, in
    order. See the module docstring. ``drain_s``: in real-time mode, how long to wait at the
    end for the pair in flight."""
    from tqdm import tqdm

    from .lane_process import LaneProcess

    r = _Recorder()
    nan = np.full((4, 4), np.nan)
    realtime = isinstance(lane, LaneProcess)
    answers: "queue.Queue[Tuple[PairJob, Any, float]]" = queue.Queue()
    rec_of: Dict[int, int] = {}                   # frame index -> recording index
    if realtime:
        lane._on_result = lambda job, est, ms: answers.put((job, est, ms))
    bar = tqdm(total=None if total is None else max(total, 0), desc=desc, unit="scan",
               disable=not progress)

    def apply(job: PairJob, est: Any, ms: float) -> None:
        ps = odo.apply(job, est)
        if ps is None:
            return
        i, j = rec_of[ps.target_index], rec_of[ps.source_index]
        levels = getattr(est, "levels", None)
        T_net = levels[-1] if levels is not None else None
        r.pairs.append((i, j))
        r.rel_est.append(ps.relative_lidar if ps.accepted else nan)
        r.rel_net.append(T_net if T_net is not None else nan)
        r.accepted.append(bool(ps.accepted))
        r.reg_ms.append(float(ms))
        base = r.net_of.get(ps.target_index)
        if T_net is not None and base is not None:
            r.net_of[ps.source_index] = base @ T_net
        if not ps.accepted:
            r.pair_rejected.append((j, ps.reason))
            tqdm.write(f"WARNING: pair ({i}, {j}) not published: {ps.reason}")
        if ps.reanchored:     # the source's tracked pose is the pair's now
            row = r.pos_of.get(ps.source_index)
            if row is not None:
                f = job.source
                r.poses[row] = f.pose_lidar if f.scan.to_stamp is None \
                    else f.pose_lidar @ f.scan.to_stamp
                r.verified[row] = True
                r.tracked_from[row] = i

    with warnings.catch_warnings():
        warnings.simplefilter("always")
        for k, stamp, frame_id, pts in frames:
            bar.update(1)
            t0 = time.perf_counter()
            try:
                step = odo.process(pts, stamp, frame_id)
            except ScanRejected as exc:
                r.skipped.append((k, str(exc)))
                tqdm.write(f"WARNING: scan {k} skipped: {exc}")
                continue
            track_ms = (time.perf_counter() - t0) * 1e3
            if step.heading_note:
                tqdm.write(f"scan {k}: {step.heading_note}")
            rec_of[step.index] = k
            r.pos_of[step.index] = len(r.idx)
            r.idx.append(k)
            r.stamps.append(stamp)
            r.poses.append(step.pose_lidar)
            r.verified.append(bool(step.accepted))
            r.tracked_from.append(rec_of.get(step.target_index, -1)
                                  if step.accepted and step.target_index is not None else -1)
            r.track_ms.append(track_ms)
            if step.index == 0:
                r.net_of[0] = np.eye(4)
            if not step.accepted:
                r.rejected.append((k, step.reason))
                tqdm.write(f"WARNING: scan {k} rejected by tracking: {step.reason}")
            if step.job is not None and lane is not None:
                r.offered += 1
                if realtime:
                    lane.offer(step.job)
                else:
                    t1 = time.perf_counter()
                    est = lane.register(step.job)
                    apply(step.job, est, (time.perf_counter() - t1) * 1e3)
            while realtime and not answers.empty():
                apply(*answers.get_nowait())
            bar.set_postfix(ms=f"{track_ms:.0f}", rejected=len(r.rejected))
    if realtime:                     # the pair in flight, if any
        deadline = time.monotonic() + drain_s
        while (lane.busy or lane._job is not None) and time.monotonic() < deadline \
                and lane.alive:
            time.sleep(0.01)
        while not answers.empty():
            apply(*answers.get_nowait())
    bar.close()

    def stack(a, shape):
        return np.stack(a) if a else np.zeros((0,) + shape)

    net = [r.net_of.get(i, nan) for i in sorted(r.pos_of, key=r.pos_of.get)]
    return RunRecord(
        indices=np.asarray(r.idx, dtype=np.int64), stamps=np.asarray(r.stamps, dtype=np.int64),
        poses=stack(r.poses, (4, 4)), verified=np.asarray(r.verified, dtype=bool),
        tracked_from=np.asarray(r.tracked_from, dtype=np.int64),
        track_ms=np.asarray(r.track_ms, dtype=np.float64), net_poses=stack(net, (4, 4)),
        pairs=np.asarray(r.pairs, dtype=np.int64).reshape(-1, 2),
        rel_est=stack(r.rel_est, (4, 4)), rel_net=stack(r.rel_net, (4, 4)),
        accepted=np.asarray(r.accepted, dtype=bool), reg_ms=np.asarray(r.reg_ms, dtype=np.float64),
        offered=r.offered, skipped=r.skipped, rejected=r.rejected,
        pair_rejected=r.pair_rejected, reanchored=odo.n_reanchored,
        pair_reanchored=odo.n_pairs_reanchored)


def kitti_frames(seq, start: int = 0, stop: Optional[int] = None) -> Iterable[FrameIn]:
    """The scans of a ``KittiSequence`` [start, stop) as run_odometry input (stamps from
    times.txt, frame id "velodyne")."""
    for i in range(start, len(seq) if stop is None else min(stop, len(seq))):
        yield i, int(round(seq.times[i] * 1e9)), "velodyne", seq.scan(i)


def measure_heading(frames: Iterable[FrameIn], refine_config=None, max_scans: int = 80,
                    config=None):
    """The driving direction of a recording's first scans, measured as the node measures it
    (``Odometry(heading="auto")``: from tracking's verified steps, GICP alone, no network:
    the direction must not depend on the network it is for) -> the
    ``heading.HeadingEstimator`` over the first ``max_scans`` (decided, then revised;
    ``heading_deg`` None when they did not decide it).
    For the network-alone evaluation, where nothing else verifies motion. Unusable scans are
    skipped."""
    from ..registration.pipeline import RegistrationPipeline
    from ..registration.refine import RefineConfig
    from .heading import HeadingConfig

    pipe = RegistrationPipeline(None, refine="gicp", refine_config=refine_config or RefineConfig(),
                                seeds=("prior", "identity"))
    odo = Odometry(pipe, gap=1, heading="auto", heading_config=config or HeadingConfig())
    for n, (_, stamp, frame_id, pts) in enumerate(frames):
        if n >= max_scans:
            break
        try:
            odo.process(pts, stamp, frame_id)
        except ScanRejected:
            continue
    return odo.heading_estimator
