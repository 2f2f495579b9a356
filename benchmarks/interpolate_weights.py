#!/usr/bin/env python3
"""Weight-space interpolation of two weight files of one network (WiSE-FT, Wortsman et al.,
CVPR 2022): theta = (1 - alpha) theta_A + alpha theta_B, e.g. A the shipped weights and B
the same network fine-tuned on a real drive. Fine-tuning forgets what A knew; the average
often keeps most of both.

    .venv/bin/python benchmarks/interpolate_weights.py regformer_ros/weights/regformer_synthetic.pt \\
        adapted.pt --alpha 0.5 --out wise_0.5.pt

Floating-point tensors are averaged in float32 and written as float32; other tensors (counts)
are taken from B. The two files must hold the same network (config and tensor shapes; the
sensor geometry may differ, A's is kept).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from regformer_ros.registration.registrar import WeightsError, read_weights  # noqa: E402


def interpolate(a: dict, b: dict, alpha: float) -> dict:
    """Two weight blobs (``registrar.read_weights``) -> the interpolated blob."""
    net = lambda blob: {k: v for k, v in blob["config"].items() if k != "sensor"}  # noqa: E731
    if net(a) != net(b):
        raise WeightsError("the two weight files hold different networks (configs differ)")
    ka, kb = set(a["model"]), set(b["model"])
    if ka != kb:
        raise WeightsError(f"the two weight files differ in tensors: {sorted(ka ^ kb)[:5]}")
    model = {}
    for k, tb in b["model"].items():
        ta = a["model"][k]
        if ta.shape != tb.shape:
            raise WeightsError(f"tensor {k}: shapes {tuple(ta.shape)} and {tuple(tb.shape)}")
        if tb.is_floating_point():
            model[k] = (1.0 - alpha) * ta.float() + alpha * tb.float()
        else:
            model[k] = tb.clone()
    meta = {"interpolated": {"alpha": alpha, "a": dict(a.get("meta", {})).get("data"),
                             "b_meta": dict(b.get("meta", {}))}}
    # A's config: its sensor geometry (the image the network was trained for; a run adapted
    # with --sensor auto records its first sequence's); either is only the default image
    return {**{k: v for k, v in a.items() if k not in ("model", "meta")}, "model": model,
            "meta": meta}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("a", help="weight file A (alpha 0)")
    p.add_argument("b", help="weight file B (alpha 1)")
    p.add_argument("--alpha", type=float, required=True, help="share of B, in [0, 1]")
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)
    if not 0.0 <= args.alpha <= 1.0:
        p.error("--alpha must be in [0, 1]")
    blob = interpolate(read_weights(args.a), read_weights(args.b), args.alpha)
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    torch.save(blob, args.out)
    print(f"wrote {args.out}: {1 - args.alpha:g} x {args.a} + {args.alpha:g} x {args.b}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
