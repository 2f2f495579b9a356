"""The run's metrics.csv (one row per ``log_every`` steps and per validation) and curves.png."""
from __future__ import annotations

import csv
import math
from pathlib import Path
from typing import Any, Dict, List

import numpy as np

from ..metrics import save_figure

#: metrics.csv columns (training rows leave the val_* columns empty and vice versa).
CSV_FIELDS = ("step", "epoch", "loss", "trans3", "rot3", "trans2", "rot2", "trans1", "rot1",
              "trans0", "rot0", "corr3", "corr2", "corr1", "corr0", "k_t", "k_r", "l2sp", "distill",
              "distill_pairs", "lr", "grad_norm",
              "pairs_per_s", "wall_s",
              "val_pairs", "val_rr3", "val_rte3", "val_rre3", "val_rr0", "val_rte0", "val_rre0")



def csv_truncate(path: Path, max_step: int) -> None:
    """Drop rows logged after ``max_step`` (a run that went on past its last checkpoint)."""
    if not path.is_file():
        return
    with open(path, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r.get("step") and int(r["step"]) <= max_step]
    csv_write(path, rows, mode="w")


def csv_write(path: Path, rows: List[Dict[str, Any]], mode: str = "a") -> None:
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
