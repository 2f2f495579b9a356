"""``regformer``: the user-facing command-line tool.

Each subcommand lives in its own module ``regformer_ros.cli.<name>`` that defines
``add_arguments(parser)`` and ``run(args) -> int``. Modules are imported lazily so that
``regformer --help`` is fast and a subcommand's heavy imports (torch, rclpy) load only
when it runs. A subcommand reports bad input by raising ``CliError`` (one line, exit 2).
"""
from __future__ import annotations

import argparse
import importlib
import sys
from typing import Dict, List, Optional

#: name -> one-line help. Order is the order shown in --help.
SUBCOMMANDS: Dict[str, str] = {
    "demo": "end-to-end demo on generated data (simulate, bag, node, replay, report)",
    "bench": "time projection and the full network on a synthetic full-resolution pair",
    "simulate": "generate a synthetic KITTI-layout LiDAR sequence with ground truth",
    "kitti2bag": "convert a KITTI odometry sequence to a rosbag2 bag",
    "run": "run registration + odometry over a KITTI sequence or a bag, write a trajectory",
    "eval": "evaluate pair registration with the paper's protocol (RR, RTE, RRE)",
    "train": "train the network on KITTI-layout data",
    "replay": "publish a rosbag2 bag's topics through rclpy (ros2 bag play stand-in)",
}


class CliError(Exception):
    """Bad input to a command-line tool: printed as one line, exit status 2."""


def load_registrar(weights: str, device: str, **kwargs):
    """Registrar.load for a CLI tool: bad weights / device -> CliError; warns when untrained."""
    from ..registrar import Registrar, WeightsError

    try:
        reg = Registrar.load(weights, device=device, **kwargs)
    except (WeightsError, RuntimeError, ValueError) as exc:
        raise CliError(str(exc)) from None
    if not reg.trained:
        print("WARNING: UNTRAINED network (no trained weights): poses are meaningless", file=sys.stderr)
    return reg


def _load(name: str):
    return importlib.import_module(f"regformer_ros.cli.{name}")


def build_parser(argv_cmd: Optional[str] = None) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="regformer",
        description="RegFormer LiDAR registration: tools around the ROS 2 registration node.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in SUBCOMMANDS.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        if name == argv_cmd:  # only the chosen subcommand's module is imported
            try:
                mod = _load(name)
            except ModuleNotFoundError as exc:
                if exc.name == f"regformer_ros.cli.{name}":
                    raise CliError(f"subcommand {name!r} is not available in this build") from None
                raise
            mod.add_arguments(p)
            p.set_defaults(_run=mod.run)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    cmd = next((a for a in argv if not a.startswith("-")), None)
    try:
        parser = build_parser(cmd if cmd in SUBCOMMANDS else None)
        args = parser.parse_args(argv)
        if not getattr(args, "_run", None):
            parser.print_help()
            return 0 if not argv or argv[0] in ("-h", "--help") else 2
        return int(args._run(args) or 0)
    except CliError as exc:
        print(f"regformer: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("regformer: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
