#!/usr/bin/env python3
"""Record (or compare against) what training produces on a fixed tiny run, bit for bit: the
check that a refactoring of ``regformer_ros.train`` changed no behaviour.

Three runs on two short simulated sequences (16 x 256 rays, seeds 0 and 1), one thread:

- ``fresh``: 6 steps, a worker process, validation every 2 steps, dropout and augmentation;
- ``resumed``: the same run stopped at step 3 and resumed (``--resume auto``) to step 6;
- ``init_amp_free``: 3 steps from the first run's ``last.pt`` (``init``), no worker, no
  validation, warm-up and a tight gradient clip.

Recorded: every step's loss, gradient norm, learning rate and loss terms, the validations,
and every tensor of each run's ``last.pt`` / ``best.pt`` (model, loss, optimiser and RNG
states; per part, one hash and each array's sum).

    .venv/bin/python benchmarks/train_snapshot.py record .cache/train_before.npz
    .venv/bin/python benchmarks/train_snapshot.py compare .cache/train_before.npz
"""
from __future__ import annotations

import argparse
import hashlib
import sys
import tempfile
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
from _snapshot import record_or_compare  # noqa: E402  (benchmarks/, beside this file)


def _flatten(prefix: str, obj, out: dict) -> None:
    import torch

    if isinstance(obj, torch.Tensor):
        out[prefix] = obj.detach().cpu().numpy()
    elif isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(f"{prefix}/{k}", v, out)
    elif isinstance(obj, (list, tuple)):
        for i, v in enumerate(obj):
            _flatten(f"{prefix}/{i}", v, out)
    elif isinstance(obj, (int, float, bool, np.number, np.ndarray)):
        out[prefix] = np.asarray(obj)


def _digest(prefix: str, flat: dict, out: dict) -> None:
    """A checkpoint part (every tensor of the model, the loss, the optimiser ...) as one
    SHA-256 over its arrays in key order, plus each array's float64 sum (so a difference shows
    where and how large): the file stays small."""
    h = hashlib.sha256()
    sums = []
    for k in sorted(flat):
        a = np.ascontiguousarray(flat[k])
        h.update(k.encode() + str(a.dtype).encode() + str(a.shape).encode() + a.tobytes())
        sums.append(float(a.astype(np.float64).sum()) if a.dtype.kind in "fiub" else 0.0)
    out[prefix + "#sha256"] = np.frombuffer(h.digest(), np.uint8)
    out[prefix + "#sums"] = np.asarray(sums)


def _record_run(tag: str, res, out_dir: Path, out: dict) -> None:
    import torch

    for k, h in enumerate(res.history):
        for key, v in h.items():
            out[f"{tag}/history/{k}/{key}"] = np.asarray(v)
    for k, v in enumerate(res.validations):
        for key, x in v.items():
            out[f"{tag}/val/{k}/{key}"] = np.asarray(x)
    out[f"{tag}/step"] = np.asarray(res.step)
    out[f"{tag}/epoch"] = np.asarray(res.epoch)
    for name in ("last.pt", "best.pt"):
        p = out_dir / name
        if p.is_file():
            ck = torch.load(p, map_location="cpu", weights_only=False)
            for part in ("model", "loss", "optimizer", "scheduler", "step", "epoch",
                         "epoch_step", "best_val", "rng", "steps_per_epoch"):
                if part in ck:
                    flat: dict = {}
                    _flatten(part, ck[part], flat)
                    # the main process's python and numpy global generators are saved for
                    # resume but never seeded (nothing in training draws from them), so their
                    # states differ from process to process: leave them out
                    flat = {k: v for k, v in flat.items()
                            if not (part == "rng" and ("/python/" in k or "/numpy/" in k))}
                    _digest(f"{tag}/{name}/{part}", flat, out)


def snapshot() -> dict:
    import torch

    from regformer_ros.data.simulate import SimConfig, simulate_sequence
    from regformer_ros.protocol import SensorConfig
    from regformer_ros.train import TrainConfig, train

    torch.set_num_threads(1)
    tiny = SensorConfig(height=16, width=256, fov_up_deg=2.0, fov_down_deg=-24.8)
    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        root = tmp / "sim"
        for seq, seed, n in (("00", 0, 8), ("01", 1, 5)):
            simulate_sequence(root, seq, SimConfig(seed=seed, frames=n, sensor=tiny),
                              progress=False)
        base = dict(root=str(root), train_seqs=["00"], val_seqs=["01"], gaps=[2],
                    val_gaps=[2], batch_size=2, workers=1, sensor=tiny, log_every=1,
                    progress=False, seed=0, threads=1, val_every=2, val_pairs=3,
                    save_every=1000, max_steps=6)
        res = train(TrainConfig(out=str(tmp / "fresh"), **base))
        _record_run("fresh", res, tmp / "fresh", out)
        train(TrainConfig(out=str(tmp / "resumed"), **{**base, "max_steps": 3}))
        res = train(TrainConfig(out=str(tmp / "resumed"), resume="auto", **base))
        _record_run("resumed", res, tmp / "resumed", out)
        res = train(TrainConfig(out=str(tmp / "init"), **{
            **base, "max_steps": 3, "workers": 0, "val_seqs": [], "init":
            str(tmp / "fresh" / "last.pt"), "warmup_steps": 2, "clip_grad": 0.5}))
        _record_run("init", res, tmp / "init", out)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mode", choices=("record", "compare"))
    ap.add_argument("file", type=Path)
    args = ap.parse_args()
    return record_or_compare(args.mode, args.file, snapshot())


if __name__ == "__main__":
    sys.exit(main())
