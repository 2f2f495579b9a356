"""``regformer interpolate``: weight-space interpolation of two weight files of one network
(WiSE-FT, Wortsman et al., CVPR 2022): theta = (1 - alpha) theta_A + alpha theta_B, e.g. A
the shipped weights and B the same network fine-tuned on your robot's drive. Fine-tuning
forgets what A knew; the average often keeps most of both
(``registrar.interpolate_weights``).

    regformer interpolate regformer_ros/weights/regformer_synthetic.pt adapted.pt \\
        --alpha 0.3 --out mine.pt
"""
from __future__ import annotations

import argparse

from .main import CliError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("a", help="weight file A (alpha 0), e.g. the shipped weights")
    p.add_argument("b", help="weight file B (alpha 1), e.g. the fine-tuned ones")
    p.add_argument("--alpha", type=float, required=True, help="share of B, in [0, 1]")
    p.add_argument("--out", required=True, help="the weight file to write")


def run(args: argparse.Namespace) -> int:
    import torch

    from ..fileio import atomic_write
    from ..registration.registrar import WeightsError, interpolate_weights, read_weights

    try:
        blob = interpolate_weights(read_weights(args.a), read_weights(args.b), args.alpha)
    except WeightsError as exc:
        raise CliError(str(exc)) from None
    with atomic_write(args.out) as tmp:      # creates the folder; never a half-written file
        torch.save(blob, tmp)
    print(f"wrote {args.out}: {1 - args.alpha:g} x {args.a} + {args.alpha:g} x {args.b}")
    return 0
