"""The simulated data sets the shipped weights were trained and measured on, as recipes: one
home for their seeds, scenes and lengths (``scripts/make_randomized_dataset.sh`` writes them;
``benchmarks/adaptation_real.py --rehearse-v4`` regenerates the training part).

A recipe row is (split, sequence, seed, frames, scene, randomize):
  train  00-23  random layouts with randomised sensor and drive, seeds 1100-1123, 200 frames
         24-31  the original street, seeds 1000-1007, 200 frames (what the first weights knew)
  val    32-35  random + randomised, seeds 2100-2103, 120 frames
  test   00-03  random + randomised, seeds 7100-7103, 200 frames, never trained on

    python -m regformer_ros.data.recipes ROOT_TRAIN ROOT_TEST   # one line per sequence, for xargs
"""
from __future__ import annotations

import sys
from typing import List, NamedTuple


class Recipe(NamedTuple):
    split: str          # "train", "val" or "test"
    seq: int            # sequence number in its root
    seed: int
    frames: int
    scene: str          # simulate.SimConfig.scene
    randomize: bool     # randomised sensor and drive


def randomized_dataset() -> List[Recipe]:
    """The v4 weights' data (issue 10's second training run), in sequence order."""
    rows = [Recipe("train", i, 1100 + i, 200, "random", True) for i in range(24)]
    rows += [Recipe("train", i, 1000 + i - 24, 200, "street", False) for i in range(24, 32)]
    rows += [Recipe("val", i, 2100 + i - 32, 120, "random", True) for i in range(32, 36)]
    rows += [Recipe("test", i, 7100 + i, 200, "random", True) for i in range(4)]
    return rows


def main(argv=None) -> int:
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 2 or args[0] in ("-h", "--help"):
        print(__doc__)
        return 0 if args and args[0] in ("-h", "--help") else 2
    train, test = args
    for r in randomized_dataset():
        flag = " --randomize" if r.randomize else ""
        print(f"{test if r.split == 'test' else train} {r.seq} {r.seed} {r.frames} "
              f"--scene {r.scene}{flag}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
