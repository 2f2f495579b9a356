"""Pseudo ground truth for unlabelled sequences: the registration pipeline is the teacher.

Self-supervised adaptation (``regformer train --pseudo-labels``): a recording without poses (a
KITTI-layout sequence without ``poses/XX.txt``, e.g. a bag written out by ``regformer
bag2kitti``) is registered scan by scan with both lanes, as ``regformer run`` does (every
pair through the network lane): the tracking lane aligns each scan against its local map
(with the finer map on too, ``TEACHER_MAP_FINE_VOXEL``), the network lane registers each
gap-1 pair (network proposal, GICP, verification, the check against tracking). The tracked
poses become the training targets; every pair whose span contains a step that either lane did
not verify (or a scan that was skipped as malformed) is left out.

The teacher's relative poses are millimetre-accurate where verification accepts them
(README, "Accuracy"), so over a training gap of 10 they carry centimetres of drift at most,
against the network's decimetres; the network learns the sensor and the streets, not the
teacher's errors.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Optional

import numpy as np

from ..fileio import atomic_write
from ..geometry import invert_transform

#: The teacher's tracking map continues on this finer voxel map (``RefineConfig.
#: map_fine_voxel``): offline, the precision is worth its 30 ms per scan.
TEACHER_MAP_FINE_VOXEL = 0.5


@dataclass
class PseudoLabels:
    """The teacher's trajectory of one sequence.

    Attributes:
        poses_lidar: (N, 4, 4) float64 scan -> first-scan frame (LiDAR), NaN where a scan was
            skipped.
        step_ok: (N,) bool, ``step_ok[k]``: scan k was registered to the scan before it and
            verification accepted the pair (False at k = 0 and for skipped scans).
        teacher: description of the pipeline that made them.
    """

    poses_lidar: np.ndarray
    step_ok: np.ndarray
    teacher: str = ""

    def __len__(self) -> int:
        return len(self.step_ok)

    def pair_ok(self, i: int, j: int) -> bool:
        """Whether pair (i, j), i < j, rests on accepted steps only."""
        return bool(self.step_ok[i + 1:j + 1].all()) and np.isfinite(
            self.poses_lidar[[i, j]]).all()

    def pair_gt(self, i: int, j: int) -> np.ndarray:
        """(4, 4) pseudo ground truth mapping scan j's points into scan i's frame."""
        return invert_transform(self.poses_lidar[i]) @ self.poses_lidar[j]

    @property
    def accepted(self) -> int:
        return int(self.step_ok.sum())

    def save(self, path) -> None:
        """Write an .npz (atomically: ``fileio.atomic_write``)."""
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as tmp, open(tmp, "wb") as f:
            np.savez(f, poses_lidar=self.poses_lidar, step_ok=self.step_ok,
                     teacher=np.array(self.teacher))

    @classmethod
    def load(cls, path) -> "PseudoLabels":
        with np.load(path) as z:
            poses, ok = z["poses_lidar"], z["step_ok"]
            teacher = str(z["teacher"]) if "teacher" in z else ""
        if poses.ndim != 3 or poses.shape[1:] != (4, 4) or ok.shape != (len(poses),):
            raise ValueError(f"{path}: not a pseudo-label file (poses {poses.shape}, "
                             f"step_ok {ok.shape})")
        return cls(poses.astype(np.float64), ok.astype(bool), teacher)


def pseudo_label_sequence(seq, pipeline, progress: bool = True,
                          stop: Optional[int] = None) -> PseudoLabels:
    """Run both lanes over a KittiSequence with ``pipeline`` at gap 1 and keep the steps both
    verified.

    Args:
        seq: a ``KittiSequence`` (its poses, if any, are not read).
        pipeline: a ``RegistrationPipeline`` with geometric refinement (``mode == "gicp"``):
            the network alone cannot verify its own estimates, so it cannot be the teacher.
        stop: label scans [0, stop) only.
    Raises:
        ValueError: the pipeline does not refine.
    """
    from ..odometry.lanes import NetworkLane
    from ..odometry.odometry import Odometry
    from ..odometry.runner import kitti_frames, run_odometry

    if pipeline.mode != "gicp":
        raise ValueError("pseudo labels need the pipeline with GICP refinement and "
                         f"verification (refine gicp), not refine {pipeline.mode!r}")
    n = len(seq) if stop is None else min(stop, len(seq))
    # offline, precision before speed: the teacher's tracking continues on a finer map
    cfg = pipeline.refine_config
    pipeline.set_refine_config(replace(cfg, map_fine_voxel=TEACHER_MAP_FINE_VOXEL))
    try:
        rec = run_odometry(Odometry(pipeline, gap=1), kitti_frames(seq, 0, n), total=n,
                           progress=progress, desc=f"pseudo labels {seq.seq}",
                           lane=NetworkLane(pipeline))
    finally:
        pipeline.set_refine_config(cfg)
    poses = np.full((n, 4, 4), np.nan)
    poses[rec.indices] = rec.poses
    # a step is kept where both lanes verified it: tracking from the scan before (a step
    # over a skipped scan is not kept), and the network lane's pair of the two, consistent
    # with tracking (``Odometry.apply``'s chain check)
    tracked = np.zeros(n, bool)
    tracked[rec.indices] = rec.verified & (rec.tracked_from == rec.indices - 1)
    paired = np.zeros(n, bool)
    for (i, j), good in zip(rec.pairs, rec.accepted):
        paired[j] = bool(good) and i == j - 1
    return PseudoLabels(poses, tracked & paired, pipeline.describe())
