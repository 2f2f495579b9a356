"""The training loop: schedule, steps, logging, validation, checkpoints, signals and the
time limit, on one process or under torchrun (DDP)."""
from __future__ import annotations

import logging
import math
import os
import signal
import threading
import time
from contextlib import nullcontext
from pathlib import Path
from typing import Any, Dict, List, Optional

import numpy as np
import torch
import torch.distributed as dist
from torch.utils.data import DataLoader, Subset

from ..data.dataset import DatasetError, PairDataset, collate_pairs, worker_init
from ..metrics import format_summary
from .checkpoint import (atomic_save, checkpoint_blob, load_checkpoint,
                         rng_state, set_rng_state)
from .config import TrainConfig, TrainError, TrainResult
from .data import ResumableSampler, pseudo_labels, to_device
from .distributed import Dist, all_reduce, gather_objects, setup_distributed
from .log import csv_truncate, csv_write, plot_curves
from .model import TrainStep, build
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
        return _train(cfg, d, device)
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


def _datasets(cfg: TrainConfig, out: Path, d: Dist, proj_sensor):
    """Training pairs (augmented; pseudo-labelled where poses are missing and asked for) and
    the validation subset (None without validation sequences)."""
    labels = pseudo_labels(cfg, out, d) if cfg.pseudo_labels else None
    try:
        train_ds = PairDataset(cfg.root, cfg.train_seqs, cfg.gaps,
                               cfg.augmentation if cfg.augment else None, proj_sensor, cfg.seed,
                               labels=labels)
        val_ds = (PairDataset(cfg.root, cfg.val_seqs, cfg.val_gaps, None, proj_sensor,
                              max_pairs=cfg.val_pairs) if cfg.val_seqs else None)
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


def _train(cfg: TrainConfig, d: Dist, device: torch.device) -> TrainResult:
    from tqdm import tqdm

    out = Path(cfg.out)
    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    elif d.enabled and device.type == "cpu":
        torch.set_num_threads(max(1, (os.cpu_count() or 1) // max(d.local_world, 1)))
    if out.exists() and not out.is_dir():
        raise TrainError(f"--out is not a directory: {out}")

    ckpt_path = _checkpoint_to_resume(cfg, out)
    ckpt = load_checkpoint(ckpt_path) if ckpt_path else None

    amp_dtype = resolve_amp_dtype(cfg, device)
    autocast = ((lambda: torch.autocast(device.type, dtype=amp_dtype)) if amp_dtype
                else nullcontext)

    # ---- model, loss, data
    model, loss_fn = build(cfg, ckpt)
    sensor = model.cfg.sensor
    proj_sensor = sensor if cfg.project_in_workers else None
    train_ds, val_ds = _datasets(cfg, out, d, proj_sensor)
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

    step, epoch, epoch_step, wall_before, best_val, best_key = _restore(
        ckpt, opt, sched, scaler, cfg, d, device, steps_per_epoch)

    data_info = {"train": train_ds.describe(), "val": val_ds.describe() if val_ds else None}
    result = TrainResult(step=step, epoch=epoch)
    csv_path, png_path = out / "metrics.csv", out / "curves.png"
    if d.main:
        out.mkdir(parents=True, exist_ok=True)
        if ckpt is not None:
            csv_truncate(csv_path, step)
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
        rngs = gather_objects(d, rng_state(device))
        path = out / path_name
        if d.main:
            wall = wall_before + time.perf_counter() - t_start
            meta = {"data": data_info, "steps": step, "epochs": step / steps_per_epoch,
                    "batch_size": cfg.batch_size, "world_size": d.world, "wall_time_s": wall,
                    "val": val, "best_val": best_val, "torch": torch.__version__,
                    "device": device.type}
            atomic_save(checkpoint_blob(
                model=model, loss_fn=loss_fn, opt=opt, sched=sched, scaler=scaler, step=step,
                epoch=epoch, epoch_step=epoch_step, steps_per_epoch=steps_per_epoch, rngs=rngs,
                wall_time_s=wall, best_val=best_val, train_config=cfg, meta=meta), path)
        return path

    window: List[Dict[str, float]] = []
    t_window = time.perf_counter()
    bad_steps = 0
    stopped = ""
    bar = tqdm(total=max_steps, initial=step, unit="step", dynamic_ncols=True,
               disable=not (cfg.progress and d.main), desc="train")
    last_val: Optional[Dict[str, float]] = None
    try:
        with StopFlag() as stop_flag:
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
                    b = to_device(batch, device)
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
                    flags = all_reduce(d, [float(stop_flag.set), float(
                        cfg.time_limit_s is not None and elapsed >= cfg.time_limit_s)], device)
                    halt = "signal" if flags[0] else ("time_limit" if flags[1] else "")

                    if step % cfg.log_every == 0 or finished or halt:
                        keys = ["loss", "grad_norm"] + [k for k in stats]
                        means = all_reduce(
                            d, [float(np.mean([w[k] for w in window])) for k in keys], device,
                            mean=True)
                        dt = max(time.perf_counter() - t_window, 1e-9)
                        row = dict(zip(keys, means), step=step, epoch=round(step / steps_per_epoch, 4),
                                   lr=lr_now, pairs_per_s=len(window) * cfg.batch_size * d.world / dt,
                                   wall_s=wall_before + elapsed)
                        if d.main:
                            csv_write(csv_path, [row])
                            bar.set_postfix(loss=f"{row['loss']:.3f}", lr=f"{lr_now:.2e}",
                                            pairs_s=f"{row['pairs_per_s']:.2f}")
                        window, t_window = [], time.perf_counter()

                    do_val = val_loader is not None and (
                        (cfg.val_every and step % cfg.val_every == 0)
                        or (not cfg.val_every and end_of_epoch) or finished or halt)
                    s = (validate(model, val_loader, device, autocast, d,
                                   lambda: stop_flag.set) if do_val else None)
                    if s is not None:
                        last_val = {"step": step, "pairs": s["0"]["pairs"]}
                        for lvl in ("3", "0"):
                            last_val.update({f"rr{lvl}": s[lvl]["rr"],
                                             f"rte{lvl}": s[lvl]["rte_mean"],
                                             f"rre{lvl}": s[lvl]["rre_mean"]})
                        result.validations.append(last_val)
                        key = val_score(s["0"])
                        improved = key > best_key
                        if improved:
                            best_key, best_val = key, dict(last_val)
                        if d.main:
                            csv_write(csv_path, [{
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
