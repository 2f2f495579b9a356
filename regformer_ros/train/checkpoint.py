"""Checkpoints and weight files: the training state (``last.pt`` / ``best.pt``, exact resume),
RNG states as plain data, and the export to a small inference-only weight file.

The weight format itself (format tag, version, model config, state dict) has one home,
``registrar.weights_blob``; a checkpoint is that blob plus the training state.
"""
from __future__ import annotations

import copy
import dataclasses
import random
import time
from pathlib import Path
from typing import Any, Dict, Optional

import numpy as np
import torch

from ..fileio import atomic_write
from ..registration.registrar import (WeightsError, build_model, read_weights, save_weights,
                                      weights_blob)
from .config import TrainError

CHECKPOINT_KIND = "regformer_ros.train_checkpoint"


def rng_state(device: torch.device) -> Dict[str, Any]:
    name, keys, pos, has_gauss, cached = np.random.get_state()
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"name": str(name), "keys": torch.from_numpy(keys.astype(np.int64)),
                       "pos": int(pos), "has_gauss": int(has_gauss), "cached": float(cached)}}
    if device.type == "cuda":
        state["cuda"] = torch.cuda.get_rng_state(device)
    return state


def set_rng_state(state: Dict[str, Any], device: torch.device) -> None:
    torch.set_rng_state(state["torch"])
    py = state["python"]
    random.setstate((py[0], tuple(py[1]), py[2]))
    n = state["numpy"]
    np.random.set_state((n["name"], n["keys"].numpy().astype(np.uint32), n["pos"],
                         n["has_gauss"], n["cached"]))
    if device.type == "cuda" and "cuda" in state:
        torch.cuda.set_rng_state(state["cuda"], device)


def plain_data(obj: Any) -> Any:
    """Config values -> plain data (dicts, lists, str, numbers) for the checkpoint."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain_data(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {str(k): plain_data(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain_data(v) for v in obj]
    if isinstance(obj, np.generic):
        obj = obj.item()
    if obj is None:
        return None
    for t in (bool, int, float, str):     # exact types: subclasses do not load weights_only
        if isinstance(obj, t):
            return t(obj)
    return str(obj)


def atomic_save(obj: Any, path: Path) -> None:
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


def checkpoint_blob(*, model, loss_fn, opt, sched, scaler, step: int, epoch: int,
                    epoch_step: int, steps_per_epoch: int, rngs, wall_time_s: float,
                    best_val, train_config, meta: Dict[str, Any]) -> Dict[str, Any]:
    """The full training state: a weight file (``weights_blob``) plus optimiser, scheduler,
    grad scaler, loss weights, position in the epoch, every rank's RNG states and the config."""
    blob = weights_blob(model, plain_data(meta))
    blob.update({
        "kind": CHECKPOINT_KIND,
        "loss": {k: v.detach().cpu() for k, v in loss_fn.state_dict().items()},
        "optimizer": opt.state_dict(), "scheduler": sched.state_dict(),
        "scaler": scaler.state_dict() if scaler.is_enabled() else {},
        "step": step, "epoch": epoch, "epoch_step": epoch_step,
        "steps_per_epoch": steps_per_epoch, "rng": rngs, "wall_time_s": wall_time_s,
        "best_val": plain_data(best_val), "train_config": plain_data(train_config),
    })
    return blob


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
        save_weights(tmp, model, plain_data(meta))
    return out
