"""Training: data, multi-level loss, schedule, checkpoints, validation, DDP, export.

One module per concern: ``config`` (TrainConfig, the one place that validates and documents
the options), ``data`` (sampler, pseudo labels), ``model`` (network, loss, step module),
``loop`` (the schedule and the steps), ``validate``, ``checkpoint`` (state, resume, export;
the weight format itself lives in ``registrar``), ``log`` (metrics.csv, curves.png) and
``distributed``.

    from regformer_ros.train import TrainConfig, train
    result = train(TrainConfig(root="/data/kitti", out="runs/a"))

Single process on CPU or CUDA, or several processes under ``torchrun`` (DistributedDataParallel
over NCCL on CUDA, gloo on CPU; ``--batch-size`` is per process). Only rank 0 writes files.

Run directory (``TrainConfig.out``):
    last.pt       full training state (model config + weights, loss k_t / k_r, optimiser,
                  scheduler, grad scaler, step / epoch, RNG states of every rank, the config),
                  written every ``save_every`` steps, at each validation and at the end;
    best.pt       the same, at the best validation so far (RR of the finest level, then the
                  lower mean RTE);
    metrics.csv   one row per ``log_every`` steps (window means) and one per validation;
    curves.png    loss and validation RR / RTE against the step, refreshed at each validation.
Both checkpoints are weight files too: ``Registrar.load("RUN/best.pt")`` works. Files are
written atomically (``fileio.atomic_write``: temporary file, then ``os.replace``).

Exact resume: the sampler order is a function of (seed, epoch), the augmentation of
(seed, epoch, index), and the checkpoint holds every RNG that the step consumes (dropout), so
``resume`` continues with the batch and the loss the uninterrupted run would have had.
"""
from __future__ import annotations

from .checkpoint import CHECKPOINT_KIND, export_weights, load_checkpoint
from .config import TrainConfig, TrainError, TrainResult
from .log import CSV_FIELDS, plot_curves, read_metrics
from .loop import lr_factor, train
from .model import make_loss, run_model

__all__ = ["CHECKPOINT_KIND", "CSV_FIELDS", "TrainConfig", "TrainError", "TrainResult",
           "export_weights", "load_checkpoint", "lr_factor", "make_loss", "plot_curves",
           "read_metrics", "run_model", "train"]
