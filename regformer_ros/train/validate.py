"""Validation of a run: the paper's pair metrics per level, and the ranking of checkpoints."""
from __future__ import annotations

import math
from typing import Any, Callable, Dict, Optional, Tuple

import numpy as np
import torch
from torch.utils.data import DataLoader

from ..metrics import registration_summary
from ..model.regformer import RegFormer, RegFormerOutput
from .distributed import Dist, gather_objects
from .data import to_device
from .model import run_model

def validate(model: RegFormer, loader: DataLoader, device: torch.device, autocast,
              d: Dist, stop: Callable[[], bool] = lambda: False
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
                b = to_device(batch, device)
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
    parts = gather_objects(d, part)
    if any(p[0] for p in parts):
        return None
    I = np.concatenate([p[1] for p in parts])
    order = np.unique(I, return_index=True)[1]
    E3 = np.concatenate([p[2] for p in parts])[order]
    E0 = np.concatenate([p[3] for p in parts])[order]
    G = np.concatenate([p[4] for p in parts])[order]
    return {"3": registration_summary(E3, G), "0": registration_summary(E0, G)}


def val_score(summary0: Optional[Dict[str, float]]) -> Tuple[float, float]:
    """Validation ranking key: higher RR, then lower mean RTE (finest level)."""
    if not summary0:
        return (-math.inf, -math.inf)
    rr = summary0["rr"]
    rte = summary0["rte_mean"]
    return (rr if math.isfinite(rr) else -math.inf, -rte if math.isfinite(rte) else -math.inf)
