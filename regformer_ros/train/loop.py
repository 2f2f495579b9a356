"""The training loop: schedule, steps, logging, validation, checkpoints, signals and the
time limit, on one process or under torchrun (DDP). ``train(cfg)`` validates the config and
runs a ``Trainer``: set-up in ``__init__``, then ``run`` -> ``_epoch`` -> ``_step`` and, after
a step, ``_log`` / ``_validate`` / ``save``."""
from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Subset

from ..data.dataset import DatasetError, PairDataset, sequence_key, collate_pairs, worker_init
from ..metrics import format_summary
from .checkpoint import (atomic_save, checkpoint_blob, load_checkpoint,
                         rng_state, set_rng_state)
from .config import TrainConfig, TrainError, TrainResult
from .data import ResumableSampler, pseudo_labels, to_device
from .distributed import Dist, all_reduce, gather_objects, setup_distributed
from .log import csv_truncate, csv_write, plot_curves
from .model import (TrainStep, batch_subset, build, distill_loss, read_init, run_model,
                    teacher_network)
from .validate import val_score, validate

log = logging.getLogger("regformer_ros.train")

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


class StopFlag:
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


def resolve_amp_dtype(cfg: TrainConfig, device: torch.device) -> Optional[torch.dtype]:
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
    d, device = setup_distributed(cfg.device)
    try:
        return Trainer(cfg, d, device).run()
    finally:
        torch.set_num_threads(threads)      # train() as a library call leaves no trace
        if d.initialised_here and dist.is_initialized():
            dist.destroy_process_group()


def _checkpoint_to_resume(cfg: TrainConfig, out: Path) -> Optional[Path]:
    """The checkpoint ``cfg.resume`` names (auto: OUT/last.pt if there); refuses to start a
    fresh run over an existing one."""
    if cfg.resume == "auto":
        return out / "last.pt" if (out / "last.pt").is_file() else None
    if cfg.resume:
        path = Path(cfg.resume)
        if not path.is_file():
            raise TrainError(f"checkpoint not found: {path}")
        return path
    if (out / "last.pt").is_file():
        raise TrainError(f"{out} already holds a run (last.pt): pass --resume auto to continue "
                         "it, or choose another --out")
    return None


def per_sequence_images(cfg: TrainConfig, image) -> Dict[str, Any]:
    """Sequence id -> the network image its scans are projected into: the size of ``image``
    (the network's) over the sequence's own LiDAR FOV (``cfg.seq_sensors``), else ``image``."""
    from ..protocol import network_geometry

    if cfg.sensor_exact or not cfg.project_in_workers:
        raise TrainError("per-sequence sensors need the LiDAR geometry (not --beams / "
                         "--columns) and the projection in the workers (not "
                         "--project-on-device)")
    named = {sequence_key(k): v for k, v in cfg.seq_sensors.items()}
    seqs = [sequence_key(q) for q in list(cfg.train_seqs) + list(cfg.val_seqs)]
    return {q: network_geometry(named[q], image) if q in named else image for q in seqs}


def _datasets(cfg: TrainConfig, out: Path, d: Dist, proj_sensor):
    """Training pairs (augmented; pseudo-labelled where poses are missing and asked for) and
    the validation subset (None without validation sequences)."""
    labels = pseudo_labels(cfg, out, d) if cfg.pseudo_labels else None
    try:
        train_ds = PairDataset(cfg.root, cfg.train_seqs, cfg.gaps,
                               cfg.augmentation if cfg.augment else None, proj_sensor, cfg.seed,
                               labels=labels, heading=cfg.heading)
        val_ds = (PairDataset(cfg.root, cfg.val_seqs, cfg.val_gaps, None, proj_sensor,
                              max_pairs=cfg.val_pairs, heading=cfg.heading)
                  if cfg.val_seqs else None)
    except DatasetError as exc:
        raise TrainError(str(exc)) from None
    return train_ds, val_ds


def _restore(ckpt, opt, sched, scaler, cfg: TrainConfig, d: Dist, device: torch.device,
             steps_per_epoch: int):
    """Optimiser, schedule, scaler, position and RNG streams from ``ckpt`` (or a fresh start)
    -> (step, epoch, epoch_step, wall_before, best_val, best_key)."""
    step = epoch = epoch_step = 0
    wall_before = 0.0
    best_key = (-math.inf, -math.inf)
    best_val: Optional[Dict[str, float]] = None
    if ckpt is None:
        torch.manual_seed(cfg.seed + 1 + d.rank)   # dropout stream per rank
        return step, epoch, epoch_step, wall_before, best_val, best_key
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
        set_rng_state(states[d.rank], device)
    else:
        log.warning("resume: world size or data differ from the checkpoint's; the run "
                    "continues but not bit-exactly")
        torch.manual_seed(cfg.seed + 7919 * step + d.rank)
    if epoch_step >= steps_per_epoch:
        epoch, epoch_step = epoch + 1, 0
    return step, epoch, epoch_step, wall_before, best_val, best_key


class Trainer:
    """One training run on this process: ``Trainer(cfg, d, device).run()``.

    ``__init__`` sets the run up (checkpoint to resume, network and loss, data, optimiser,
    schedule, restored position and RNG streams); ``run`` is the epoch loop; ``_step`` one
    optimiser step; ``_log`` / ``_validate`` / ``save`` what happens after a step. The loop's
    position (``step``, ``epoch``, ``epoch_step``) and the best validation are attributes, so
    a checkpoint written at any point holds the state of that point.
    """

    def __init__(self, cfg: TrainConfig, d: Dist, device: torch.device):
        from tqdm import tqdm

        self.cfg, self.d, self.device = cfg, d, device
        self.out = out = Path(cfg.out)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        elif d.enabled and device.type == "cpu":
            torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(d.local_world, 1)))
        if out.exists() and not out.is_dir():
            raise TrainError(f"--out is not a directory: {out}")

        self.ckpt_path = _checkpoint_to_resume(cfg, out)
        ckpt = load_checkpoint(self.ckpt_path) if self.ckpt_path else None

        self.amp_dtype = amp_dtype = resolve_amp_dtype(cfg, device)
        self.autocast = ((lambda: torch.autocast(device.type, dtype=amp_dtype)) if amp_dtype
                         else nullcontext)

        # ---- model, loss, data
        self.model, self.loss_fn = model, loss_fn = build(cfg, ckpt)
        proj_sensor = model.cfg.sensor if cfg.project_in_workers else None
        if cfg.seq_sensors:
            proj_sensor = per_sequence_images(cfg, model.cfg.sensor)
        self.train_ds, self.val_ds = train_ds, val_ds = _datasets(cfg, out, d, proj_sensor)
        model.to(device).train()
        loss_fn.to(device).train()
        step_mod = TrainStep(model, loss_fn, self.autocast)
        if d.enabled:
            from torch.nn.parallel import DistributedDataParallel as DDP

            self.engine = DDP(step_mod,
                              device_ids=[device.index] if device.type == "cuda" else None)
        else:
            self.engine = step_mod
        self.params = list(model.parameters()) + list(loss_fn.parameters())
        # L2-SP anchor: --init's weights themselves (also when resuming), never the resumed ones
        self.anchor: Optional[List[Tuple[torch.nn.Parameter, torch.Tensor]]] = None
        if cfg.l2sp > 0:
            init = read_init(cfg)["model"]
            self.anchor = [(p, init[name].detach().to(device, p.dtype))
                           for name, p in model.named_parameters()]
        # distillation teacher: --init's network, frozen (also when resuming)
        self.teacher = teacher_network(cfg, model).to(device) if cfg.distill > 0 else None
        self.opt = torch.optim.Adam(self.params, lr=cfg.lr, betas=tuple(cfg.betas),
                                    weight_decay=cfg.weight_decay)

        self.sampler = ResumableSampler(train_ds, d.world, d.rank, cfg.seed)
        self.steps_per_epoch = self.sampler.num_samples // cfg.batch_size
        if self.steps_per_epoch < 1:
            raise TrainError(f"{len(train_ds)} training pairs are fewer than one batch "
                             f"({cfg.batch_size} per process x {d.world} processes)")
        loader_kw = dict(collate_fn=collate_pairs, num_workers=cfg.workers,
                         pin_memory=device.type == "cuda",
                         worker_init_fn=worker_init if cfg.workers else None)
        # persistent workers: forking a trainer of a few GB every epoch costs seconds (copy
        # on write)
        self.loader = DataLoader(train_ds, batch_size=cfg.batch_size, sampler=self.sampler,
                                 drop_last=True,
                                 generator=torch.Generator().manual_seed(cfg.seed),
                                 persistent_workers=cfg.workers > 0, **loader_kw)
        self.val_loader = None
        if val_ds is not None:
            shard = Subset(val_ds, list(range(d.rank, len(val_ds), d.world)))
            self.val_loader = DataLoader(shard, batch_size=cfg.batch_size, shuffle=False,
                                         generator=torch.Generator().manual_seed(cfg.seed),
                                         **loader_kw)

        spe = self.steps_per_epoch
        self.sched = torch.optim.lr_scheduler.LambdaLR(
            self.opt, lambda s: lr_factor(s, spe, cfg))
        self.scaler = torch.amp.GradScaler("cuda", enabled=amp_dtype == torch.float16)
        self.max_steps = cfg.max_steps or cfg.epochs * spe

        (self.step, self.epoch, self.epoch_step, self.wall_before, self.best_val,
         self.best_key) = _restore(ckpt, self.opt, self.sched, self.scaler, cfg, d, device, spe)

        self.data_info = {"train": train_ds.describe(),
                          "val": val_ds.describe() if val_ds else None}
        self.result = TrainResult(step=self.step, epoch=self.epoch)
        self.csv_path, self.png_path = out / "metrics.csv", out / "curves.png"
        if d.main:
            out.mkdir(parents=True, exist_ok=True)
            if ckpt is not None:
                csv_truncate(self.csv_path, self.step)
            n_val = len(val_ds) if val_ds else 0
            tqdm.write(
                f"regformer train: {len(train_ds)} training pairs (seqs "
                f"{' '.join(train_ds.sequences)}, gaps {' '.join(map(str, train_ds.gaps))}), "
                f"{n_val} validation pairs; {spe} steps/epoch x batch {cfg.batch_size} x "
                f"{d.world} process(es); {model.num_parameters():,} parameters; device {device}"
                f"{' amp ' + str(amp_dtype).replace('torch.', '') if amp_dtype else ''}; "
                f"{'resuming ' + str(self.ckpt_path) + ' at step ' + str(self.step) if ckpt else 'fresh start'}")

        self.t_start = time.perf_counter()
        self.window: List[Dict[str, float]] = []     # steps since the last metrics.csv row
        self.t_window = time.perf_counter()
        self.bad_steps = 0                           # consecutive non-finite steps
        self.last_val: Optional[Dict[str, float]] = None

    # ---- after a step
    def save(self, path_name: str, val: Optional[Dict[str, float]]) -> Path:
        """Write the training state to OUT/``path_name`` (rank 0; collective under DDP)."""
        d, device = self.d, self.device
        rngs = gather_objects(d, rng_state(device))
        path = self.out / path_name
        if d.main:
            wall = self.wall_before + time.perf_counter() - self.t_start
            meta = {"data": self.data_info, "steps": self.step,
                    "epochs": self.step / self.steps_per_epoch,
                    "batch_size": self.cfg.batch_size, "world_size": d.world,
                    "wall_time_s": wall, "val": val, "best_val": self.best_val,
                    "torch": torch.__version__, "device": device.type}
            atomic_save(checkpoint_blob(
                model=self.model, loss_fn=self.loss_fn, opt=self.opt, sched=self.sched,
                scaler=self.scaler, step=self.step, epoch=self.epoch,
                epoch_step=self.epoch_step, steps_per_epoch=self.steps_per_epoch, rngs=rngs,
                wall_time_s=wall, best_val=self.best_val, train_config=self.cfg, meta=meta),
                path)
        return path

    def _log(self, stats: Dict[str, float], lr_now: float, elapsed: float) -> None:
        """One metrics.csv row: the means of the steps since the last row (all ranks)."""
        d = self.d
        keys = ["loss", "grad_norm"] + [k for k in stats]
        means = all_reduce(d, [float(np.mean([w[k] for w in self.window])) for k in keys],
                           self.device, mean=True)
        dt = max(time.perf_counter() - self.t_window, 1e-9)
        row = dict(zip(keys, means), step=self.step,
                   epoch=round(self.step / self.steps_per_epoch, 4), lr=lr_now,
                   pairs_per_s=len(self.window) * self.cfg.batch_size * d.world / dt,
                   wall_s=self.wall_before + elapsed)
        if d.main:
            csv_write(self.csv_path, [row])
            self.bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{lr_now:.2e}",
                                 pairs_s=f"{row['pairs_per_s']:.2f}")
        self.window, self.t_window = [], time.perf_counter()

    def _validate(self, stop_flag: StopFlag) -> None:
        """Validate, log, rank against the best so far (and save best.pt when better)."""
        from tqdm import tqdm

        d = self.d
        s = validate(self.model, self.val_loader, self.device, self.autocast, d,
                     lambda: stop_flag.set)
        if s is None:
            return
        step = self.step
        last_val = {"step": step, "pairs": s["0"]["pairs"]}
        for lvl in ("3", "0"):
            last_val.update({f"rr{lvl}": s[lvl]["rr"], f"rte{lvl}": s[lvl]["rte_mean"],
                             f"rre{lvl}": s[lvl]["rre_mean"]})
        self.last_val = last_val
        self.result.validations.append(last_val)
        key = val_score(s["0"])
        improved = key > self.best_key
        if improved:
            self.best_key, self.best_val = key, dict(last_val)
        if d.main:
            csv_write(self.csv_path, [{
                "step": step, "epoch": round(step / self.steps_per_epoch, 4),
                "wall_s": self.wall_before + time.perf_counter() - self.t_start,
                "val_pairs": last_val["pairs"],
                **{f"val_{k}": v for k, v in last_val.items() if k not in ("step", "pairs")}}])
            tqdm.write(f"step {step} val {format_summary(s['3'], 'level 3')}")
            tqdm.write(f"step {step} val {format_summary(s['0'], 'level 0')}"
                       f"{'  (best)' if improved else ''}")
            self._plot()
        if improved:
            self.result.best = self.save("best.pt", last_val)

    def _plot(self) -> None:
        try:
            plot_curves(self.csv_path, self.png_path)
        except Exception as exc:  # a plot must never stop training
            log.warning("could not draw %s: %s", self.png_path, exc)

    # ---- the loop
    def _step(self, batch) -> Tuple[Dict[str, float], Dict[str, float]]:
        """One optimiser step on ``batch``; advances the position.

        Returns:
            the step's record (step, loss, grad_norm, lr and the loss terms) and the loss
            terms alone.
        """
        cfg, opt, scaler = self.cfg, self.opt, self.scaler
        b = to_device(batch, self.device)
        total, stats, out = self.engine(b)
        if self.teacher is not None:
            total, stats = self._distill(b, out, total, stats)
        if self.anchor is not None:
            l2sp = sum(((p - q) ** 2).sum() for p, q in self.anchor)
            stats = {**stats, "l2sp": float(l2sp.detach())}
            total = total + cfg.l2sp * l2sp
        opt.zero_grad(set_to_none=True)
        scaler.scale(total).backward()
        scaler.unscale_(opt)
        gnorm = float(torch.nn.utils.clip_grad_norm_(
            self.params, cfg.clip_grad if cfg.clip_grad > 0 else math.inf))
        if scaler.is_enabled():
            scaler.step(opt)
            scaler.update()
        elif math.isfinite(gnorm):
            opt.step()
        lr_now = opt.param_groups[0]["lr"]
        self.sched.step()
        loss_val = float(total.detach())
        finite = math.isfinite(loss_val) and math.isfinite(gnorm)
        self.bad_steps = 0 if finite or scaler.is_enabled() else self.bad_steps + 1
        if self.bad_steps >= 20:
            raise TrainError(f"training diverged: 20 consecutive non-finite steps "
                             f"(at step {self.step + 1}); lower --lr or use --clip-grad")
        self.step += 1
        self.epoch_step += 1
        if self.epoch_step >= self.steps_per_epoch:
            self.epoch, self.epoch_step = self.epoch + 1, 0
        rec = {"step": self.step, "loss": loss_val, "grad_norm": gnorm, "lr": lr_now, **stats}
        self.result.history.append(rec)
        self.window.append(rec)
        self.bar.update(1)
        return rec, stats

    def _distill(self, b, out, total, stats):
        """``total`` + W x the distillation loss on the batch's labelled pairs (those of
        sequences with poses); logs ``distill`` (the unweighted loss, 0 when the batch has
        none) and ``distill_pairs``."""
        idx = torch.tensor([k for k, (seq, _, _) in enumerate(b["pairs"])
                            if seq not in self.train_ds.pseudo], dtype=torch.long)
        n = len(idx)
        if n == 0:
            return total, {**stats, "distill": 0.0, "distill_pairs": 0.0}
        with torch.no_grad(), self.autocast():
            ref = run_model(self.teacher, batch_subset(b, idx))
        idx = idx.to(out.trans[0].device)
        mine = type(out)([q[idx] for q in out.quats], [t[idx] for t in out.trans])
        loss = distill_loss(mine, ref, self.loss_fn.level_weights)
        stats = {**stats, "distill": float(loss.detach()), "distill_pairs": float(n)}
        return total + self.cfg.distill * loss, stats

    def _epoch(self, stop_flag: StopFlag) -> str:
        """The rest of the current epoch -> why the run stopped ('' to go on)."""
        cfg, d = self.cfg, self.d
        self.sampler.set_epoch(self.epoch)
        self.train_ds.set_epoch(self.epoch)
        self.sampler.skip = self.epoch_step * cfg.batch_size
        batches = iter(self.loader)
        while True:
            try:
                batch = next(batches)
            except StopIteration:
                return ""
            except RuntimeError:
                if not stop_flag.set:
                    raise
                # a worker died of the same signal; save() is collective under DDP, where
                # the other ranks may not reach it
                if not d.enabled:
                    self.result.last = self.save("last.pt", self.last_val)
                return "signal"
            epoch_before = self.epoch
            rec, stats = self._step(batch)
            end_of_epoch = self.epoch != epoch_before

            finished = self.step >= self.max_steps or self.epoch >= cfg.epochs
            elapsed = time.perf_counter() - self.t_start
            flags = all_reduce(d, [float(stop_flag.set), float(
                cfg.time_limit_s is not None and elapsed >= cfg.time_limit_s)], self.device)
            halt = "signal" if flags[0] else ("time_limit" if flags[1] else "")

            if self.step % cfg.log_every == 0 or finished or halt:
                self._log(stats, rec["lr"], elapsed)
            do_val = self.val_loader is not None and (
                (cfg.val_every and self.step % cfg.val_every == 0)
                or (not cfg.val_every and end_of_epoch) or finished or halt)
            if do_val:
                self._validate(stop_flag)
            if self.step % cfg.save_every == 0 or do_val or finished or halt:
                self.result.last = self.save("last.pt", self.last_val)
            if not self.window:                  # pairs/s: not counting validation, saving
                self.t_window = time.perf_counter()
            if finished or halt:
                return halt or ("max_steps" if self.step >= self.max_steps else "epochs")
            if end_of_epoch:
                return ""

    def run(self) -> TrainResult:
        from tqdm import tqdm

        cfg, d, out, result = self.cfg, self.d, self.out, self.result
        stopped = ""
        self.bar = tqdm(total=self.max_steps, initial=self.step, unit="step",
                        dynamic_ncols=True, disable=not (cfg.progress and d.main), desc="train")
        try:
            with StopFlag() as stop_flag:
                while not stopped:
                    if self.step >= self.max_steps:
                        stopped = "max_steps"
                    elif self.epoch >= cfg.epochs:
                        stopped = "epochs"
                    else:
                        stopped = self._epoch(stop_flag)
        finally:
            self.bar.close()
            # persistent workers: stop them now, not at interpreter exit (no public API)
            it = getattr(self.loader, "_iterator", None)
            if it is not None and hasattr(it, "_shutdown_workers"):
                it._shutdown_workers()
            self.loader._iterator = None
        if d.main and self.csv_path.is_file():
            self._plot()
        if result.last is None and d.main:
            result.last = out / "last.pt" if (out / "last.pt").is_file() else None
        if result.best is None and d.main and (out / "best.pt").is_file():
            result.best = out / "best.pt"
        result.step, result.epoch, result.stopped = self.step, self.epoch, stopped
        result.wall_time_s = self.wall_before + time.perf_counter() - self.t_start
        if d.enabled:
            dist.barrier()
        return result
