"""The trainer's data side: the resumable sampler, moving batches to the device, and pseudo
labels for sequences without poses (self-supervised adaptation, ``data.pseudo``)."""
from __future__ import annotations

import logging
import sys
from pathlib import Path
from typing import Any, Dict

import torch
import torch.distributed as dist
from torch.utils.data import DistributedSampler

from .config import TrainConfig, TrainError
from .distributed import Dist

log = logging.getLogger("regformer_ros.train")

def to_device(batch: Dict[str, Any], device: torch.device) -> Dict[str, Any]:
    nb = device.type == "cuda"
    return {k: (v.to(device, non_blocking=nb) if isinstance(v, torch.Tensor) and k != "T" else v)
            for k, v in batch.items()}


class ResumableSampler(DistributedSampler):
    """DistributedSampler (seeded shuffle per epoch, one shard per rank) that can start
    ``skip`` samples into this rank's shard, to resume in the middle of an epoch.

    Yields (epoch, index) keys: ``PairDataset`` draws the augmentation of that epoch, so
    persistent DataLoader workers (which never see ``set_epoch``) stay in step.
    """

    def __init__(self, dataset, num_replicas: int, rank: int, seed: int):
        super().__init__(dataset, num_replicas=num_replicas, rank=rank, shuffle=True,
                         seed=seed, drop_last=False)
        self.skip = 0

    def __iter__(self):
        return iter([(self.epoch, i) for i in list(super().__iter__())[self.skip:]])

    def __len__(self) -> int:
        return self.num_samples - self.skip


def pseudo_labels(cfg: TrainConfig, out: Path, d: Dist) -> Dict[str, Any]:
    """Teacher poses of the training sequences that have none (``data.pseudo``).

    Computed once with the full pipeline on the CPU and cached in OUT/pseudo_labels/XX.npz,
    so that a resumed run (and every DDP rank after rank 0) reads the same labels.
    """
    from ..data.kitti import KittiFormatError, KittiSequence
    from ..data.pseudo import PseudoLabels, pseudo_label_sequence

    labels: Dict[str, Any] = {}
    pipe = pipe_lidar = None
    for seq_id in cfg.train_seqs:
        try:
            seq = KittiSequence(cfg.root, seq_id)
        except KittiFormatError:
            continue                              # PairDataset reports it
        if seq.has_ground_truth:
            continue
        path = out / "pseudo_labels" / f"{seq.seq}.npz"
        if d.enabled and d.rank != 0:
            dist.barrier()                        # rank 0 writes them first
        if not path.is_file():
            lidar = (cfg.seq_sensors or {}).get(seq.seq, cfg.sensor)
            if pipe is None or lidar != pipe_lidar:
                from ..registration.pipeline import RegistrationPipeline
                from ..registration.registrar import Registrar, WeightsError

                teacher = cfg.teacher or cfg.init or "default"
                try:
                    reg = Registrar.load(teacher, device="cpu")
                except (WeightsError, RuntimeError, ValueError) as exc:
                    raise TrainError(f"teacher weights {teacher}: {exc}") from None
                if lidar is not None and not cfg.sensor_exact:
                    log.info("pseudo labels %s: %s", seq.seq, reg.adapt_to(lidar))  # as the node
                pipe, pipe_lidar = RegistrationPipeline(reg, refine="gicp"), lidar
                log.info("pseudo labels: teacher %s (%s)", teacher, pipe.describe())
            lab = pseudo_label_sequence(seq, pipe, progress=cfg.progress)
            lab.save(path)
        else:
            lab = PseudoLabels.load(path)
        if d.enabled and d.rank == 0:
            dist.barrier()
        n = max(len(lab) - 1, 1)
        msg = (f"pseudo labels {seq.seq}: {lab.accepted} of {len(lab) - 1} steps accepted "
               f"({100 * lab.accepted / n:.1f} %), rejected steps left out ({path})")
        log.info(msg)
        if cfg.progress:
            print(msg, file=sys.stderr)
        labels[seq.seq] = lab
    if not labels:
        log.info("pseudo labels: every training sequence has poses; none needed")
    return labels
