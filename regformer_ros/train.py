"""Training loop: data, multi-level loss, schedule, checkpoints, validation, DDP, export.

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

import copy
import csv
import dataclasses
import logging
import math
import os
import random
import signal
import sys
import threading
import time
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch
import torch.distributed as dist
import torch.nn as nn
from torch.utils.data import DataLoader, DistributedSampler, Subset

from . import protocol
from .data.dataset import DatasetError, PairDataset, collate_pairs, worker_init
from .fileio import atomic_write
from .metrics import format_summary, registration_summary, save_figure
from .model.loss import RegFormerLoss
from .model.regformer import RegFormer, RegFormerConfig, RegFormerOutput
from .protocol import PAPER_AUGMENTATION, PAPER_GAP, Augmentation, OptimConfig, SensorConfig
from .registrar import WEIGHTS_FORMAT, WEIGHTS_VERSION, WeightsError, build_model, read_weights, \
    resolve_device, save_weights

log = logging.getLogger(__name__)

CHECKPOINT_KIND = "regformer_ros.train_checkpoint"
_OPT = OptimConfig()

#: metrics.csv columns (training rows leave the val_* columns empty and vice versa).
CSV_FIELDS = ("step", "epoch", "loss", "trans3", "rot3", "trans2", "rot2", "trans1", "rot1",
              "trans0", "rot0", "corr3", "corr2", "corr1", "corr0", "k_t", "k_r", "lr", "grad_norm",
              "pairs_per_s", "wall_s",
              "val_pairs", "val_rr3", "val_rte3", "val_rre3", "val_rr0", "val_rte0", "val_rre0")


class TrainError(RuntimeError):
    """Bad training input (data, checkpoint, options) or a diverged run; one-line message."""


@dataclass
class TrainConfig:
    """Every option of a training run (defaults: the paper's recipe, protocol.OptimConfig).

    Model: a fresh network uses ``model_config`` (default ``RegFormerConfig()``) with the
    ``sensor`` / ``dropout`` overrides; ``init`` starts from a weight file's network (same
    overrides); ``resume`` takes the checkpoint's network (overrides must agree).
    """

    root: str
    out: str
    train_seqs: Sequence[str] = protocol.KITTI_TRAIN_SEQS
    val_seqs: Sequence[str] = protocol.KITTI_VAL_SEQS
    gaps: Sequence[int] = (PAPER_GAP,)
    val_gaps: Sequence[int] = (PAPER_GAP,)
    augment: bool = True
    augmentation: Augmentation = PAPER_AUGMENTATION   # source rotation ranges when augment
    epochs: int = _OPT.epochs
    max_steps: Optional[int] = None
    batch_size: int = _OPT.batch_size            # per process
    lr: float = _OPT.lr
    betas: Tuple[float, float] = _OPT.betas
    weight_decay: float = _OPT.weight_decay
    lr_decay: float = _OPT.lr_decay
    lr_step_epochs: float = _OPT.lr_decay_epochs
    lr_floor: float = _OPT.lr_floor
    warmup_steps: int = 0
    clip_grad: float = 10.0                      # max gradient norm; 0 = no clipping
    val_every: Optional[int] = None              # steps; None = at the end of every epoch
    val_pairs: Optional[int] = 200               # evenly spaced subset; None = all
    save_every: int = 200                        # steps
    log_every: int = 10                          # steps
    workers: int = 2
    project_in_workers: bool = True              # False: project on the training device
    device: str = "cpu"
    amp: bool = False
    amp_dtype: str = "auto"                      # 'auto' (bf16 if supported), 'bf16', 'fp16'
    threads: Optional[int] = None
    seed: int = 0
    resume: Optional[str] = None                 # checkpoint path or 'auto' (OUT/last.pt)
    init: Optional[str] = None                   # weight file to start from
    sensor: Optional[SensorConfig] = None
    dropout: Optional[float] = None
    pose_solver: Optional[str] = None            # override RegFormerConfig.pose_solver
    corr_loss_weight: Optional[float] = None     # override RegFormerConfig.corr_loss_weight
    model_config: Optional[RegFormerConfig] = None
    time_limit_s: Optional[float] = None         # stop (and save) after this wall time
    progress: bool = True
    pseudo_labels: bool = False                  # train sequences without poses on the
    teacher: Optional[str] = None                # pipeline's verified poses (teacher: these
                                                 # weights; default: init, else the shipped)

    def validate(self) -> None:
        checks = [
            (self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}"),
            (self.max_steps is None or self.max_steps >= 1,
             f"max_steps must be >= 1, got {self.max_steps}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.lr > 0, f"lr must be positive, got {self.lr}"),
            (0 < self.lr_decay <= 1, f"lr_decay must be in (0, 1], got {self.lr_decay}"),
            (self.lr_step_epochs > 0, f"lr_step_epochs must be positive, got {self.lr_step_epochs}"),
            (self.lr_floor >= 0, f"lr_floor must be >= 0, got {self.lr_floor}"),
            (self.warmup_steps >= 0, "warmup_steps must be >= 0"),
            (self.clip_grad >= 0, f"clip_grad must be >= 0, got {self.clip_grad}"),
            (self.val_every is None or self.val_every >= 1, "val_every must be >= 1"),
            (self.val_pairs is None or self.val_pairs >= 1, "val_pairs must be >= 1"),
            (self.save_every >= 1, "save_every must be >= 1"),
            (self.log_every >= 1, "log_every must be >= 1"),
            (self.workers >= 0, "workers must be >= 0"),
            (self.amp_dtype in ("auto", "bf16", "fp16"),
             f"amp_dtype must be auto, bf16 or fp16, got {self.amp_dtype!r}"),
            (self.threads is None or self.threads >= 1, "threads must be >= 1"),
            (self.time_limit_s is None or self.time_limit_s > 0, "time_limit_s must be > 0"),
            (self.dropout is None or 0 <= self.dropout < 1, "dropout must be in [0, 1)"),
            (len(self.train_seqs) > 0, "no training sequences"),
        ]
        for ok, msg in checks:
            if not ok:
                raise TrainError(msg)


@dataclass
class TrainResult:
    """What a call to ``train`` did.

    Attributes:
        step, epoch: global optimiser step and epoch reached.
        history: one dict per step run in this call: step, loss (this rank's batch) and the
            per-level terms of RegFormerLoss.
        validations: one dict per validation (step, level 3 / level 0 summaries' scalars).
        last, best: checkpoint paths (rank 0; None where not written).
        stopped: 'max_steps', 'epochs', 'time_limit' or 'signal'.
        wall_time_s: training wall time, summed over resumed sessions.
    """

    step: int
    epoch: int
    history: List[Dict[str, float]] = field(default_factory=list)
    validations: List[Dict[str, float]] = field(default_factory=list)
    last: Optional[Path] = None
    best: Optional[Path] = None
    stopped: str = ""
    wall_time_s: float = 0.0


# ------------------------------------------------------------------------------------------------
# distributed helpers
# ------------------------------------------------------------------------------------------------


@dataclass
class _Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0
    local_world: int = 1
    initialised_here: bool = False

    @property
    def enabled(self) -> bool:
        return self.world > 1

    @property
    def main(self) -> bool:
        return self.rank == 0


def _setup_distributed(device: str) -> Tuple[_Dist, torch.device]:
    """Read torchrun's env vars; init the process group (nccl on CUDA, gloo on CPU)."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return _Dist(), resolve_device(device)
    d = _Dist(rank=int(os.environ.get("RANK", "0")), world=world,
              local_rank=int(os.environ.get("LOCAL_RANK", "0")),
              local_world=int(os.environ.get("LOCAL_WORLD_SIZE", "1")))
    dev = resolve_device(device)
    if dev.type == "cuda":
        if torch.cuda.device_count() < d.local_world:
            raise TrainError(f"{d.local_world} processes on this node but only "
                             f"{torch.cuda.device_count()} CUDA devices")
        dev = torch.device("cuda", d.local_rank)
        torch.cuda.set_device(dev)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if dev.type == "cuda" else "gloo")
        d.initialised_here = True
    return d, dev


def _all_reduce(d: _Dist, values: Sequence[float], device: torch.device, mean: bool = False
                ) -> List[float]:
    """Element-wise max over ranks (or the mean with ``mean=True``); identity on one process."""
    if not d.enabled:
        return list(values)
    t = torch.tensor(list(values), dtype=torch.float64, device=device)
    dist.all_reduce(t, op=dist.ReduceOp.SUM if mean else dist.ReduceOp.MAX)
    return (t / d.world if mean else t).tolist()


def _gather(d: _Dist, obj: Any) -> List[Any]:
    if not d.enabled:
        return [obj]
    out: List[Any] = [None] * d.world
    dist.all_gather_object(out, obj)
    return out


# ------------------------------------------------------------------------------------------------
# RNG state (plain data, loadable with torch.load(weights_only=True))
# ------------------------------------------------------------------------------------------------


def _rng_state(device: torch.device) -> Dict[str, Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"name": str(name), "keys": torch.from_numpy(keys.astype(np.int64)),
                       "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)}}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def _set_rng_state(state: Dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached"]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def _plain(obj: Any) -> Any:
    """Config values -> plain data (dicts, lists, str, numbers) for the checkpoint."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): _plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_plain(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if obj is None:
        return None
    for t in (bool, int, float, str):     # exact types: subclasses do not load weights_only
        if isinstance(obj, t):
            return t(obj)
    return str(obj)


# ------------------------------------------------------------------------------------------------
# schedule, step module, sampler
# ------------------------------------------------------------------------------------------------


def lr_factor(step: int, steps_per_epoch: int, cfg: TrainConfig) -> float:
    """Multiplier of the base lr after ``step`` optimiser steps.

    Linear warm-up over ``warmup_steps``, then x ``lr_decay`` every ``lr_step_epochs`` epochs
    (the authors' step decay), never below ``lr_floor``.
    """
    epoch = step / max(steps_per_epoch, 1)
    f = cfg.lr_decay ** math.floor(epoch / cfg.lr_step_epochs + 1e-9)
    f = max(f, min(1.0, cfg.lr_floor / cfg.lr))    # a floor above lr does not raise it
    if cfg.warmup_steps and step < cfg.warmup_steps:
        f *= (step + 1) / cfg.warmup_steps
    return f


class TrainStep(nn.Module):
    """Network + loss as one module (what DistributedDataParallel wraps).

    ``forward(batch)`` -> (total loss, per-level stats dict, RegFormerOutput). The network
    runs under ``autocast`` when given; the loss is computed in fp32.
    """

    def __init__(self, model: RegFormer, loss: RegFormerLoss,
                 autocast: Callable[[], Any] = nullcontext):
        super().__init__()
        self.model = model
        self.loss = loss
        self.autocast = autocast

    def forward(self, batch: Dict[str, torch.Tensor]):
        with self.autocast():
            out = run_model(self.model, batch)
        quats = [q.float() for q in out.quats]
        trans = [t.float() for t in out.trans]
        matches = [tuple(m.float() if m.is_floating_point() else m for m in lv) for lv in out.matches]
        total, stats = self.loss(quats, trans, batch["q"], batch["t"], matches)
        return total, stats, RegFormerOutput(quats, trans)


def run_model(model: RegFormer, batch: Dict[str, torch.Tensor]) -> RegFormerOutput:
    """Forward a collated batch: images (projected in the workers) or padded points."""
    if "img_s" in batch:
        return model.forward_images(batch["img_s"], batch["m_s"], batch["img_t"], batch["m_t"])
    return model(batch["source"], batch["target"], batch["source_valid"], batch["target_valid"])


def _to_device(batch: Dict[str, Any], device: torch.device) -> Dict[str, Any]:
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


# ------------------------------------------------------------------------------------------------
# checkpoints, CSV, plot
# ------------------------------------------------------------------------------------------------


def _atomic_save(obj: Any, path: Path) -> None:
    with atomic_write(path) as tmp:
        torch.save(obj, tmp)


def load_checkpoint(path) -> Dict[str, Any]:
    """Read a training checkpoint (``read_weights`` checks plus the training state)."""
    try:
        blob = read_weights(path)
    except WeightsError as exc:
        raise TrainError(str(exc)) from None
    if blob.get("kind") != CHECKPOINT_KIND or "optimizer" not in blob:
        raise TrainError(f"{path} is a weight file, not a training checkpoint "
                         "(use --init to start from it)")
    return blob


def _score(summary0: Optional[Dict[str, float]]) -> Tuple[float, float]:
    """Validation ranking key: higher RR, then lower mean RTE (finest level)."""
    if not summary0:
        return (-math.inf, -math.inf)
    rr = summary0["rr"]
    rte = summary0["rte_mean"]
    return (rr if math.isfinite(rr) else -math.inf, -rte if math.isfinite(rte) else -math.inf)


def _csv_truncate(path: Path, max_step: int) -> None:
    """Drop rows logged after ``max_step`` (a run that went on past its last checkpoint)."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("step") and int(r["step"]) <= max_step]
    _csv_write(path, rows, mode="w")


def _csv_write(path: Path, rows: List[Dict[str, Any]], mode: str = "a") -> None:
    new = mode == "w" or not path.is_file() or path.stat().st_size == 0
    with open(path, mode, newline="") as f:
        w = csv.DictWriter(f, fieldnames=CSV_FIELDS, extrasaction="ignore")
        if new:
            w.writeheader()
        for r in rows:
            w.writerow({k: _fmt(r.get(k)) for k in CSV_FIELDS})


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def read_metrics(path) -> Dict[str, np.ndarray]:
    """metrics.csv -> {'train': {col: (n,) array}, 'val': {col: (m,) array}} (NaN for blanks)."""
    with open(path, newline="") as f:
        rows = list(csv.DictReader(f))

    def cols(sel):
        return {k: np.array([float(r[k]) if r.get(k) not in (None, "") else math.nan
                             for r in sel]) for k in CSV_FIELDS}

    return {"train": cols([r for r in rows if r.get("loss")]),
            "val": cols([r for r in rows if r.get("val_rr0")])}


def plot_curves(csv_path, png_path) -> Path:
    """Training curve PNG from metrics.csv: loss (and the finest-level terms) and val RR / RTE."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    m = read_metrics(csv_path)
    tr, va = m["train"], m["val"]
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), constrained_layout=True)
    if tr["step"].size:
        a.plot(tr["step"], tr["loss"], label="total loss", lw=1.2)
        a2 = a.twinx()
        a2.semilogy(tr["step"], tr["trans0"], color="tab:green", lw=0.8, label="L_trans level 0 (m)")
        a2.semilogy(tr["step"], tr["rot0"], color="tab:red", lw=0.8, label="L_rot level 0")
        a2.legend(loc="upper right", fontsize=8)
        a.legend(loc="upper left", fontsize=8)
    a.set_xlabel("step")
    a.set_ylabel("loss")
    a.grid(True, alpha=0.3)
    a.set_title("training loss")
    if va["step"].size:
        b.plot(va["step"], 100 * va["val_rr3"], "o-", ms=3, label="RR level 3")
        b.plot(va["step"], 100 * va["val_rr0"], "o-", ms=3, label="RR level 0 (refined)")
        b2 = b.twinx()
        b2.plot(va["step"], va["val_rte3"], "s--", ms=2, color="tab:gray", lw=0.8,
                label="RTE level 3 (m)")
        b2.plot(va["step"], va["val_rte0"], "s--", ms=2, color="k", lw=0.8, label="RTE level 0 (m)")
        b2.set_ylabel("mean RTE of successes (m)")
        b2.legend(loc="lower right", fontsize=8)
        b.legend(loc="upper left", fontsize=8)
    b.set_ylim(-2, 102)
    b.set_xlabel("step")
    b.set_ylabel("registration recall (%)")
    b.grid(True, alpha=0.3)
    b.set_title("validation")
    return save_figure(fig, png_path, dpi=90)


# ------------------------------------------------------------------------------------------------
# model resolution
# ------------------------------------------------------------------------------------------------


def _with_overrides(mc: RegFormerConfig, cfg: TrainConfig) -> RegFormerConfig:
    kw = {}
    if cfg.sensor is not None:
        kw["sensor"] = cfg.sensor
    if cfg.dropout is not None:
        kw["dropout"] = cfg.dropout
    if cfg.pose_solver is not None:
        kw["pose_solver"] = cfg.pose_solver
    if cfg.corr_loss_weight is not None:
        kw["corr_loss_weight"] = cfg.corr_loss_weight
    try:
        return dataclasses.replace(mc, **kw) if kw else mc
    except ValueError as exc:
        raise TrainError(f"model config: {exc}") from None


def make_loss(mc: RegFormerConfig) -> RegFormerLoss:
    """The loss that goes with a network config (level weights, k_t / k_r, correspondence)."""
    return RegFormerLoss(mc.loss_weights, mc.k_t_init, mc.k_r_init, mc.corr_loss_weight)


def _build(cfg: TrainConfig, ckpt: Optional[Dict[str, Any]]) -> Tuple[RegFormer, RegFormerLoss]:
    if ckpt is not None:
        model = build_model(ckpt, source="checkpoint")
        for name, want in (("sensor", cfg.sensor), ("dropout", cfg.dropout),
                           ("pose_solver", cfg.pose_solver), ("corr_loss_weight", cfg.corr_loss_weight)):
            have = getattr(model.cfg, name)
            if want is not None and want != have:
                raise TrainError(f"--{name} {want} differs from the checkpoint's {have}")
        loss = make_loss(model.cfg)
        loss.load_state_dict(ckpt["loss"])
        return model, loss
    torch.manual_seed(cfg.seed)
    if cfg.init is not None:
        try:
            blob = read_weights(cfg.init)
            base = build_model(blob, source=str(cfg.init))
            mc = _with_overrides(base.cfg, cfg)
            model = build_model({"config": mc.to_dict(), "model": blob["model"]},
                                source=str(cfg.init))
        except WeightsError as exc:
            raise TrainError(str(exc)) from None
        loss = make_loss(mc)
        if isinstance(blob.get("loss"), dict):
            loss.load_state_dict(blob["loss"])
        return model, loss
    mc = _with_overrides(cfg.model_config or RegFormerConfig(), cfg)
    model = RegFormer(mc)
    return model, make_loss(mc)


# ------------------------------------------------------------------------------------------------
# validation
# ------------------------------------------------------------------------------------------------


def _validate(model: RegFormer, loader: DataLoader, device: torch.device, autocast,
              d: _Dist, stop: Callable[[], bool] = lambda: False
              ) -> Optional[Dict[str, Dict[str, Any]]]:
    """Eval-mode pass over this rank's validation shard; summaries of levels 3 and 0 over
    all ranks' pairs (on every rank), or None when ``stop()`` cut it short on any rank."""
    was_training = model.training
    model.eval()
    idx, est3, est0, gts = [], [], [], []
    aborted = False
    it = iter(loader)
    try:
        with torch.no_grad():
            for batch in it:
                if stop():
                    aborted = True
                    break
                b = _to_device(batch, device)
                with autocast():
                    out = run_model(model, b)
                lv = RegFormerOutput([x.float() for x in out.quats],
                                     [x.float() for x in out.trans]).level_transforms()
                est3.append(lv[0].double().cpu().numpy())
                est0.append(lv[-1].double().cpu().numpy())
                gts.append(batch["T"].numpy())
                idx.append(batch["index"].numpy())
    finally:
        model.train(was_training)
        if hasattr(it, "_shutdown_workers"):    # now, also when cut short or failing
            it._shutdown_workers()
        del it
    part = (aborted,
            (np.concatenate(idx) if idx else np.zeros(0, int)),
            (np.concatenate(est3) if est3 else np.zeros((0, 4, 4))),
            (np.concatenate(est0) if est0 else np.zeros((0, 4, 4))),
            (np.concatenate(gts) if gts else np.zeros((0, 4, 4))))
    parts = _gather(d, part)
    if any(p[0] for p in parts):
        return None
    I = np.concatenate([p[1] for p in parts])
    order = np.unique(I, return_index=True)[1]
    E3 = np.concatenate([p[2] for p in parts])[order]
    E0 = np.concatenate([p[3] for p in parts])[order]
    G = np.concatenate([p[4] for p in parts])[order]
    return {"3": registration_summary(E3, G), "0": registration_summary(E0, G)}


# ------------------------------------------------------------------------------------------------
# the loop
# ------------------------------------------------------------------------------------------------


class _StopFlag:
    """SIGINT / SIGTERM -> finish the current step, save, stop (a second SIGINT aborts)."""

    def __init__(self):
        self.set = False
        self._old: Dict[int, Any] = {}

    def __enter__(self):
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                self._old[sig] = signal.signal(sig, self._handle)
        return self

    def _handle(self, signum, frame):
        if self.set and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.set = True

    def __exit__(self, *exc):
        for sig, h in self._old.items():
            signal.signal(sig, h)
        return False


def _amp_dtype(cfg: TrainConfig, device: torch.device) -> Optional[torch.dtype]:
    if not cfg.amp:
        return None
    if device.type != "cuda":
        raise TrainError("--amp needs a CUDA device (mixed precision is CUDA-only here)")
    if cfg.amp_dtype == "fp16":
        return torch.float16
    if cfg.amp_dtype == "bf16" or torch.cuda.is_bf16_supported():
        return torch.bfloat16
    return torch.float16


def train(cfg: TrainConfig) -> TrainResult:
    """Run (or resume) a training run; see the module docstring. Raises TrainError."""
    cfg.validate()
    threads = torch.get_num_threads()
    d, device = _setup_distributed(cfg.device)
    try:
        return _train(cfg, d, device)
    finally:
        torch.set_num_threads(threads)      # train() as a library call leaves no trace
        if d.initialised_here and dist.is_initialized():
            dist.destroy_process_group()


def _pseudo_labels(cfg: TrainConfig, out: Path, d: _Dist) -> Dict[str, Any]:
    """Teacher poses of the training sequences that have none (``data.pseudo``).

    Computed once with the full pipeline on the CPU and cached in OUT/pseudo_labels/XX.npz,
    so that a resumed run (and every DDP rank after rank 0) reads the same labels.
    """
    from .data.kitti import KittiFormatError, KittiSequence
    from .data.pseudo import PseudoLabels, pseudo_label_sequence

    labels: Dict[str, Any] = {}
    pipe = None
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
            if pipe is None:
                from .pipeline import RegistrationPipeline
                from .registrar import Registrar, WeightsError

                teacher = cfg.teacher or cfg.init or "default"
                try:
                    reg = Registrar.load(teacher, device="cpu")
                except (WeightsError, RuntimeError, ValueError) as exc:
                    raise TrainError(f"teacher weights {teacher}: {exc}") from None
                pipe = RegistrationPipeline(reg, refine="gicp")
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


def _train(cfg: TrainConfig, d: _Dist, device: torch.device) -> TrainResult:
    from tqdm import tqdm

    out = Path(cfg.out)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    elif d.enabled and device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(d.local_world, 1)))
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out is not a directory: {out}")

    # ---- checkpoint to resume
    ckpt_path: Optional[Path] = None
    if cfg.resume == "auto":
        ckpt_path = out / "last.pt" if (out / "last.pt").is_file() else None
    elif cfg.resume:
        ckpt_path = Path(cfg.resume)
        if not ckpt_path.is_file():
            raise TrainError(f"checkpoint not found: {ckpt_path}")
    elif (out / "last.pt").is_file():
        raise TrainError(f"{out} already holds a run (last.pt): pass --resume auto to continue "
                         "it, or choose another --out")
    ckpt = load_checkpoint(ckpt_path) if ckpt_path else None

    amp_dtype = _amp_dtype(cfg, device)
    autocast = ((lambda: torch.autocast(device.type, dtype=amp_dtype)) if amp_dtype
                else nullcontext)

    # ---- model, loss, data
    model, loss_fn = _build(cfg, ckpt)
    sensor = model.cfg.sensor
    proj_sensor = sensor if cfg.project_in_workers else None
    labels = _pseudo_labels(cfg, out, d) if cfg.pseudo_labels else None
    try:
        train_ds = PairDataset(cfg.root, cfg.train_seqs, cfg.gaps,
                               cfg.augmentation if cfg.augment else None, proj_sensor, cfg.seed,
                               labels=labels)
        val_ds = (PairDataset(cfg.root, cfg.val_seqs, cfg.val_gaps, None, proj_sensor,
                              max_pairs=cfg.val_pairs) if cfg.val_seqs else None)
    except DatasetError as exc:
        raise TrainError(str(exc)) from None
    model.to(device).train()
    loss_fn.to(device).train()
    step_mod = TrainStep(model, loss_fn, autocast)
    if d.enabled:
        from torch.nn.parallel import DistributedDataParallel as DDP

        engine = DDP(step_mod, device_ids=[device.index] if device.type == "cuda" else None)
    else:
        engine = step_mod
    params = list(model.parameters()) + list(loss_fn.parameters())
    opt = torch.optim.Adam(params, lr=cfg.lr, betas=tuple(cfg.betas),
                           weight_decay=cfg.weight_decay)

    sampler = ResumableSampler(train_ds, d.world, d.rank, cfg.seed)
    steps_per_epoch = sampler.num_samples // cfg.batch_size
    if steps_per_epoch < 1:
        raise TrainError(f"{len(train_ds)} training pairs are fewer than one batch "
                         f"({cfg.batch_size} per process x {d.world} processes)")
    pin = device.type == "cuda"
    loader_kw = dict(collate_fn=collate_pairs, num_workers=cfg.workers, pin_memory=pin,
                     worker_init_fn=worker_init if cfg.workers else None)
    # persistent workers: forking a trainer of a few GB every epoch costs seconds (copy on write)
    loader = DataLoader(train_ds, batch_size=cfg.batch_size, sampler=sampler, drop_last=True,
                        generator=torch.Generator().manual_seed(cfg.seed),
                        persistent_workers=cfg.workers > 0, **loader_kw)
    val_loader = None
    if val_ds is not None:
        shard = Subset(val_ds, list(range(d.rank, len(val_ds), d.world)))
        val_loader = DataLoader(shard, batch_size=cfg.batch_size, shuffle=False,
                                generator=torch.Generator().manual_seed(cfg.seed), **loader_kw)

    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: lr_factor(s, steps_per_epoch, cfg))
    scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
    max_steps = cfg.max_steps or cfg.epochs * steps_per_epoch

    step = epoch = epoch_step = 0
    wall_before = 0.0
    best_key = (-math.inf, -math.inf)
    best_val: Optional[Dict[str, float]] = None
    if ckpt is not None:
        opt.load_state_dict(ckpt["optimizer"])
        sched.load_state_dict(ckpt["scheduler"])
        if ckpt.get("scaler"):
            scaler.load_state_dict(ckpt["scaler"])
        step, epoch, epoch_step = int(ckpt["step"]), int(ckpt["epoch"]), int(ckpt["epoch_step"])
        wall_before = float(ckpt.get("wall_time_s", 0.0))
        if ckpt.get("best_val"):
            best_val = dict(ckpt["best_val"])
            best_key = (best_val["rr0"], -best_val["rte0"] if math.isfinite(best_val["rte0"])
                        else -math.inf)
        states = ckpt.get("rng") or []
        if len(states) == d.world and ckpt.get("steps_per_epoch") == steps_per_epoch:
            _set_rng_state(states[d.rank], device)
        else:
            log.warning("resume: world size or data differ from the checkpoint's; the run "
                        "continues but not bit-exactly")
            torch.manual_seed(cfg.seed + 7919 * step + d.rank)
        if epoch_step >= steps_per_epoch:
            epoch, epoch_step = epoch + 1, 0
    else:
        torch.manual_seed(cfg.seed + 1 + d.rank)   # dropout stream per rank

    data_info = {"train": train_ds.describe(), "val": val_ds.describe() if val_ds else None}
    result = TrainResult(step=step, epoch=epoch)
    csv_path, png_path = out / "metrics.csv", out / "curves.png"
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        if ckpt is not None:
            _csv_truncate(csv_path, step)
        n_val = len(val_ds) if val_ds else 0
        tqdm.write(
            f"regformer train: {len(train_ds)} training pairs (seqs {' '.join(train_ds.sequences)}, "
            f"gaps {' '.join(map(str, train_ds.gaps))}), {n_val} validation pairs; "
            f"{steps_per_epoch} steps/epoch x batch {cfg.batch_size} x {d.world} process(es); "
            f"{model.num_parameters():,} parameters; device {device}"
            f"{' amp ' + str(amp_dtype).replace('torch.', '') if amp_dtype else ''}; "
            f"{'resuming ' + str(ckpt_path) + ' at step ' + str(step) if ckpt else 'fresh start'}")

    t_start = time.perf_counter()

    def save(path_name: str, val: Optional[Dict[str, float]]) -> Path:
        rngs = _gather(d, _rng_state(device))
        path = out / path_name
        if d.main:
            wall = wall_before + time.perf_counter() - t_start
            blob = {
                "format": WEIGHTS_FORMAT, "version": WEIGHTS_VERSION, "kind": CHECKPOINT_KIND,
                "config": model.cfg.to_dict(),
                "model": {k: v.detach().cpu() for k, v in model.state_dict().items()},
                "loss": {k: v.detach().cpu() for k, v in loss_fn.state_dict().items()},
                "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
                "scaler": scaler.state_dict() if scaler.is_enabled() else {},
                "step": step, "epoch": epoch, "epoch_step": epoch_step,
                "steps_per_epoch": steps_per_epoch, "rng": rngs, "wall_time_s": wall,
                "best_val": _plain(best_val), "train_config": _plain(cfg),
                "meta": _plain({"data": data_info, "steps": step, "epochs": step / steps_per_epoch,
                                "batch_size": cfg.batch_size, "world_size": d.world,
                                "wall_time_s": wall, "val": val, "best_val": best_val,
                                "torch": torch.__version__, "device": device.type}),
            }
            _atomic_save(blob, path)
        return path

    window: List[Dict[str, float]] = []
    t_window = time.perf_counter()
    bad_steps = 0
    stopped = ""
    bar = tqdm(total=max_steps, initial=step, unit="step", dynamic_ncols=True,
               disable=not (cfg.progress and d.main), desc="train")
    last_val: Optional[Dict[str, float]] = None
    try:
        with _StopFlag() as stop_flag:
            while not stopped:
                if step >= max_steps:
                    stopped = "max_steps"
                    break
                if epoch >= cfg.epochs:
                    stopped = "epochs"
                    break
                sampler.set_epoch(epoch)
                train_ds.set_epoch(epoch)
                sampler.skip = epoch_step * cfg.batch_size
                batches = iter(loader)
                while True:
                    try:
                        batch = next(batches)
                    except StopIteration:
                        break
                    except RuntimeError:
                        if not stop_flag.set:
                            raise
                        stopped = "signal"     # a worker died of the same signal
                        if not d.enabled:       # (save() is collective under DDP)
                            result.last = save("last.pt", last_val)
                        break
                    b = _to_device(batch, device)
                    total, stats, _ = engine(b)
                    opt.zero_grad(set_to_none=True)
                    scaler.scale(total).backward()
                    scaler.unscale_(opt)
                    gnorm = torch.nn.utils.clip_grad_norm_(
                        params, cfg.clip_grad if cfg.clip_grad > 0 else math.inf)
                    gnorm = float(gnorm)
                    if scaler.is_enabled():
                        scaler.step(opt)
                        scaler.update()
                    elif math.isfinite(gnorm):
                        opt.step()
                    lr_now = opt.param_groups[0]["lr"]
                    sched.step()
                    loss_val = float(total.detach())
                    finite = math.isfinite(loss_val) and math.isfinite(gnorm)
                    bad_steps = 0 if finite or scaler.is_enabled() else bad_steps + 1
                    if bad_steps >= 20:
                        raise TrainError(f"training diverged: 20 consecutive non-finite steps "
                                         f"(at step {step + 1}); lower --lr or use --clip-grad")
                    step += 1
                    epoch_step += 1
                    end_of_epoch = epoch_step >= steps_per_epoch
                    if end_of_epoch:
                        epoch, epoch_step = epoch + 1, 0
                    rec = {"step": step, "loss": loss_val, "grad_norm": gnorm, "lr": lr_now,
                           **stats}
                    result.history.append(rec)
                    window.append(rec)
                    bar.update(1)

                    finished = step >= max_steps or epoch >= cfg.epochs
                    elapsed = time.perf_counter() - t_start
                    flags = _all_reduce(d, [float(stop_flag.set), float(
                        cfg.time_limit_s is not None and elapsed >= cfg.time_limit_s)], device)
                    halt = "signal" if flags[0] else ("time_limit" if flags[1] else "")

                    if step % cfg.log_every == 0 or finished or halt:
                        keys = ["loss", "grad_norm"] + [k for k in stats]
                        means = _all_reduce(
                            d, [float(np.mean([w[k] for w in window])) for k in keys], device,
                            mean=True)
                        dt = max(time.perf_counter() - t_window, 1e-9)
                        row = dict(zip(keys, means), step=step, epoch=round(step / steps_per_epoch, 4),
                                   lr=lr_now, pairs_per_s=len(window) * cfg.batch_size * d.world / dt,
                                   wall_s=wall_before + elapsed)
                        if d.main:
                            _csv_write(csv_path, [row])
                            bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{lr_now:.2e}",
                                            pairs_s=f"{row['pairs_per_s']:.2f}")
                        window, t_window = [], time.perf_counter()

                    do_val = val_loader is not None and (
                        (cfg.val_every and step % cfg.val_every == 0)
                        or (not cfg.val_every and end_of_epoch) or finished or halt)
                    s = (_validate(model, val_loader, device, autocast, d,
                                   lambda: stop_flag.set) if do_val else None)
                    if s is not None:
                        last_val = {"step": step, "pairs": s["0"]["pairs"]}
                        for lvl in ("3", "0"):
                            last_val.update({f"rr{lvl}": s[lvl]["rr"],
                                             f"rte{lvl}": s[lvl]["rte_mean"],
                                             f"rre{lvl}": s[lvl]["rre_mean"]})
                        result.validations.append(last_val)
                        key = _score(s["0"])
                        improved = key > best_key
                        if improved:
                            best_key, best_val = key, dict(last_val)
                        if d.main:
                            _csv_write(csv_path, [{
                                "step": step, "epoch": round(step / steps_per_epoch, 4),
                                "wall_s": wall_before + time.perf_counter() - t_start,
                                "val_pairs": last_val["pairs"],
                                **{f"val_{k}": v for k, v in last_val.items()
                                   if k not in ("step", "pairs")}}])
                            tqdm.write(f"step {step} val {format_summary(s['3'], 'level 3')}")
                            tqdm.write(f"step {step} val {format_summary(s['0'], 'level 0')}"
                                       f"{'  (best)' if improved else ''}")
                            try:
                                plot_curves(csv_path, png_path)
                            except Exception as exc:  # a plot must never stop training
                                log.warning("could not draw %s: %s", png_path, exc)
                        if improved:
                            result.best = save("best.pt", last_val)
                    if step % cfg.save_every == 0 or do_val or finished or halt:
                        result.last = save("last.pt", last_val)
                    if not window:                  # pairs/s: not counting validation, saving
                        t_window = time.perf_counter()
                    if finished or halt:
                        stopped = halt or ("max_steps" if step >= max_steps else "epochs")
                        break
                    if end_of_epoch:
                        break
                del batches
    finally:
        bar.close()
        # persistent workers: stop them now, not at interpreter exit (no public API for it)
        it = getattr(loader, "_iterator", None)
        if it is not None and hasattr(it, "_shutdown_workers"):
            it._shutdown_workers()
        loader._iterator = None
    if d.main and csv_path.is_file():
        try:
            plot_curves(csv_path, png_path)
        except Exception as exc:
            log.warning("could not draw %s: %s", png_path, exc)
    if result.last is None and d.main:
        result.last = out / "last.pt" if (out / "last.pt").is_file() else None
    if result.best is None and d.main and (out / "best.pt").is_file():
        result.best = out / "best.pt"
    result.step, result.epoch, result.stopped = step, epoch, stopped
    result.wall_time_s = wall_before + time.perf_counter() - t_start
    if d.enabled:
        dist.barrier()
    return result


# ------------------------------------------------------------------------------------------------
# export
# ------------------------------------------------------------------------------------------------


def export_weights(checkpoint, out, dtype: str = "fp16",
                   extra_meta: Optional[Dict[str, Any]] = None) -> Path:
    """Write a small inference-only weight file (registrar format) from a checkpoint.

    Args:
        checkpoint: a training checkpoint (or any weight file).
        out: output path (written atomically).
        dtype: 'fp16' stores the parameters in half precision (half the size; the registrar
            loads them back into fp32 parameters), 'fp32' keeps them. Buffers stay fp32.
    Returns:
        the written path. The meta holds the data, steps, epochs, wall time and last / best
        validation of the checkpoint, plus ``exported_from`` and ``storage_dtype``.
    """
    if dtype not in ("fp16", "fp32"):
        raise TrainError(f"export dtype must be fp16 or fp32, got {dtype!r}")
    try:
        blob = read_weights(checkpoint)
        model = build_model(blob, source=str(checkpoint))
    except WeightsError as exc:
        raise TrainError(str(exc)) from None
    meta = copy.deepcopy(dict(blob.get("meta") or {}))
    meta.update(exported_from=str(checkpoint), storage_dtype=dtype,
                exported_at=time.strftime("%Y-%m-%dT%H:%M:%S%z"),
                parameters=model.num_parameters())
    if "loss" in blob:
        meta["k_t"] = float(blob["loss"]["k_t"])
        meta["k_r"] = float(blob["loss"]["k_r"])
    meta.update(extra_meta or {})
    if dtype == "fp16":
        for p in model.parameters():
            p.data = p.data.half()
    out = Path(out)
    with atomic_write(out) as tmp:
        save_weights(tmp, model, _plain(meta))
    return out
