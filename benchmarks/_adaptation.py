"""What the adaptation benchmarks share (``adaptation.py`` on a simulated town,
``adaptation_real.py`` on real drives): the network alone on a held-out part, and the
teacher's pseudo labels against the withheld reference."""
from __future__ import annotations

import json
import subprocess
from pathlib import Path
from typing import Sequence

import numpy as np

from regformer_ros.geometry import invert_transform, rotation_angle_deg

REPO = Path(__file__).resolve().parents[1]
R = [str(REPO / ".venv" / "bin" / "regformer")]


def evaluate(root: Path, weights: str, gap: int, out: Path, sid: str = "00",
             extra: Sequence[str] = (), quiet_stderr: bool = False) -> dict:
    """The network alone (``regformer eval --refine none``, plus ``extra`` options) on
    sequence ``sid`` of ``root`` -> its final level's rr, rte_mean, rre_mean, pairs."""
    subprocess.run(R + ["eval", "--kitti", str(root), "--seqs", sid, "--gap", str(gap),
                        "--refine", "none", "--weights", weights, *extra, "--out", str(out),
                        "--no-progress"], check=True, stdout=subprocess.DEVNULL,
                   stderr=subprocess.DEVNULL if quiet_stderr else None)
    d = json.loads((out / "eval.json").read_text())["overall"]["levels"]["0"]  # final level
    return {k: d[k] for k in ("rr", "rte_mean", "rre_mean", "pairs")}


def teacher_errors(lab, truth: np.ndarray, g: int) -> dict:
    """Pseudo labels ``lab`` (``data.pseudo.PseudoLabels``) against the withheld reference
    poses ``truth`` (N, 4, 4), over the accepted pairs at gap ``g``."""
    errs = []
    for i in range(len(truth) - g):
        if lab.pair_ok(i, i + g):
            E = invert_transform(invert_transform(truth[i]) @ truth[i + g]) @ lab.pair_gt(i, i + g)
            errs.append((np.linalg.norm(E[:3, 3]), rotation_angle_deg(E[:3, :3])))
    errs = np.asarray(errs).reshape(-1, 2)
    some = len(errs) > 0
    return {"steps_accepted": lab.accepted, "steps": len(lab) - 1, f"gap{g}_pairs": len(errs),
            f"gap{g}_rte_mean_m": float(errs[:, 0].mean()) if some else None,
            f"gap{g}_rte_max_m": float(errs[:, 0].max()) if some else None,
            f"gap{g}_rre_mean_deg": float(errs[:, 1].mean()) if some else None}


def fine_tune(root: Path, seqs: Sequence[str], weights: str, gaps: Sequence[int], lr: float,
              threads: int, run: Path, adapted: Path, extra: Sequence[str] = (),
              checkpoint: str = "last.pt") -> None:
    """``regformer train --pseudo-labels --init WEIGHTS`` on ``seqs`` of ``root`` with the
    adaptation recipe (batch 4, constant ``lr``, dropout 0, yaw +-5 deg; resumable:
    ``--resume auto``; ``extra``: the budget, ``--sensor``, validation ...), then
    ``checkpoint`` (the last one, or ``best.pt`` when it validates) exported to ``adapted``."""
    subprocess.run(R + ["train", "--root", str(root), "--train-seqs", *seqs, "--val-seqs",
                        "--pseudo-labels", "--init", weights, "--gaps", *map(str, gaps),
                        "--batch-size", "4", "--lr", str(lr), "--lr-decay", "1",
                        "--dropout", "0", "--aug-yaw", "5", "--workers", "1",
                        "--threads", str(threads), *extra, "--out", str(run),
                        "--resume", "auto", "--quiet"], check=True)
    subprocess.run(R + ["train", "--export", str(run / checkpoint), str(adapted)], check=True,
                   stdout=subprocess.DEVNULL)
