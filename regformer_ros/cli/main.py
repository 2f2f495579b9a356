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
    "bench": "time every stage of the network and the refinement, and the per-scan cost in odometry",
    "compile": "build the ahead-of-time compiled network (AOTInductor) once; later starts reuse it",
    "simulate": "generate a synthetic KITTI-layout LiDAR sequence with ground truth",
    "kitti2bag": "convert a KITTI odometry sequence to a rosbag2 bag",
    "bag2kitti": "write a bag's scans (and ground truth, if any) as a KITTI-layout sequence",
    "pcd2kitti": "write a folder of PCD scans (and reference poses, if any) as a KITTI-layout sequence",
    "run": "run registration + odometry over a KITTI sequence or a bag, write a trajectory",
    "eval": "evaluate pair registration with the paper's protocol (RR, RTE, RRE)",
    "train": "train the network on KITTI-layout data",
    "interpolate": "average two weight files of one network (WiSE-FT), e.g. shipped and fine-tuned",
    "replay": "publish a rosbag2 bag's topics through rclpy (ros2 bag play stand-in)",
}


class CliError(Exception):
    """Bad input to a command-line tool: printed as one line, exit status 2."""


def load_registrar(weights: str, device: str, **kwargs):
    """Registrar.load for a CLI tool: bad weights / device -> CliError; warns when untrained."""
    from ..registration.registrar import Registrar, WeightsError

    try:
        reg = Registrar.load(weights, device=device, **kwargs)
    except (WeightsError, RuntimeError, ValueError) as exc:
        raise CliError(str(exc)) from None
    print(reg.backend_note, file=sys.stderr)
    if not reg.trained:
        print("WARNING: UNTRAINED network (no trained weights): poses are meaningless", file=sys.stderr)
    return reg


def add_pipeline_arguments(p: argparse.ArgumentParser) -> None:
    """--backend, --refine, --seeds and --refine-set: how the registration pipeline is built."""
    from ..registration.compiled import BACKENDS
    from ..registration.pipeline import ODOMETRY_MODES, SEED_KINDS
    from ..registration.refine import REFINE_MODES

    g = p.add_argument_group("registration pipeline")
    g.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="how the network runs: auto (default) uses the compiled network if "
                        "`regformer compile` built one, else eager PyTorch; aoti builds it if "
                        "missing; eager: plain PyTorch (the reference)")
    g.add_argument("--refine", choices=REFINE_MODES, default="gicp",
                   help="gicp (default): the network proposes, GICP refines and verifies; "
                        "none: the network alone (unverified)")
    g.add_argument("--seeds", default=",".join(SEED_KINDS),
                   help=f"proposals refined by GICP, comma-separated subset of "
                        f"{','.join(SEED_KINDS)} (default all; 'prior' = constant velocity, "
                        "odometry only)")
    g.add_argument("--odometry", choices=ODOMETRY_MODES, default="local_map",
                   help="the tracking lane (run): local_map (default) aligns each scan against "
                        "a local map of recent verified scans; pairs against the previous "
                        "verified scan")
    g.add_argument("--heading", default="auto", type=_heading_arg, metavar="auto|off|DEG",
                   help="the driving direction in the LiDAR frame, which the network's input is "
                        "turned by (it learnt a forward-looking LiDAR): auto (default) measures "
                        "it from straight GICP-verified motion (decided after 2 m, then "
                        "revised) and leaves a LiDAR within 20 deg of forward as it is; off; "
                        "or degrees about z")
    g.add_argument("--refine-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a refinement setting (regformer_ros.registration.refine"
                        ".RefineConfig), e.g. --refine-set fine_voxel=0.4; repeatable")
    add_sensor_arguments(p)


def _heading_arg(value: str):
    from ..odometry.heading import parse_heading
    try:
        return parse_heading(value)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def add_sensor_arguments(p: argparse.ArgumentParser, default: str = "auto") -> None:
    """--sensor, --sensor-rows, --sensor-fov, --sensor-columns: the LiDAR's geometry."""
    from ..sensors import preset_names

    g = p.add_argument_group("sensor")
    g.add_argument("--sensor", default=default, choices=preset_names(), metavar="NAME",
                   help=f"the LiDAR: auto (detect it from the first scan, the default here: "
                        f"{default}), weights (the geometry stored with the weights) or a "
                        f"preset: {', '.join(n for n in preset_names()[2:])}")
    g.add_argument("--sensor-rows", type=int, default=0, metavar="N",
                   help="channels (overrides the preset or detection)")
    g.add_argument("--sensor-fov", type=float, nargs=2, default=None, metavar=("UP", "DOWN"),
                   help="elevation of the top and bottom channel, degrees (overrides)")
    g.add_argument("--sensor-columns", type=int, default=0, metavar="N",
                   help="firings per revolution (overrides)")


def sensor_from_args(args, sample=None):
    """The LiDAR geometry the CLI options ask for -> SensorConfig or None (the weights' own).

    With ``--sensor auto`` it is detected from ``sample()``: the first scans (a list of
    (N, 3+), or one scan), voted on over up to DETECT_VOTES of them as the node does; one
    line says what was found (stderr). Raises CliError on bad options."""
    from ..sensors import AUTO, apply_overrides, detect_over, sensor_from_options

    name = getattr(args, "sensor", None) or "weights"
    rows = getattr(args, "sensor_rows", 0) or 0
    fov = tuple(getattr(args, "sensor_fov", None) or ())
    cols = getattr(args, "sensor_columns", 0) or 0
    try:
        sensor = sensor_from_options(name, rows, fov, cols)
    except ValueError as exc:
        raise CliError(f"--sensor: {exc}") from None
    if sensor is not None or name != AUTO:
        if sensor is not None:
            print(f"sensor: {name} {sensor.height} x {sensor.width}, {sensor.fov_up_deg:+.2f} "
                  f"to {sensor.fov_down_deg:+.2f} deg (given)", file=sys.stderr)
        return sensor
    if sample is None:
        return None
    try:
        scans = sample()
        found, note, n = detect_over([scans] if hasattr(scans, "shape") else scans)
    except (ValueError, OSError) as exc:
        print(f"sensor: not detected from the first scans ({exc}); using the weights' own "
              "geometry (give --sensor)", file=sys.stderr)
        return None
    print(f"sensor detected from {n} scan{'s' if n > 1 else ''}: {found.describe()}"
          + (f" ({note})" if note else ""), file=sys.stderr)
    try:
        return apply_overrides(found.geometry, rows, fov, cols)
    except ValueError as exc:
        raise CliError(f"--sensor-*: {exc}") from None


def refine_config_from_args(args):
    """RefineConfig from --refine-set KEY=VALUE items (CliError on unknown keys or values)."""
    from dataclasses import fields

    from ..registration.refine import RefineConfig

    types = {f.name: f.type for f in fields(RefineConfig)}
    kw = {}
    for item in getattr(args, "refine_set", []) or []:
        key, sep, value = item.partition("=")
        key = key.strip().replace("-", "_")
        if not sep or key not in types:
            raise CliError(f"--refine-set {item!r}: expected KEY=VALUE with KEY one of "
                           f"{', '.join(types)}")
        try:
            kw[key] = int(value) if types[key] in ("int", int) else float(value)
        except ValueError:
            raise CliError(f"--refine-set {item!r}: {value!r} is not a number") from None
    try:
        return RefineConfig(**kw)
    except ValueError as exc:
        raise CliError(str(exc)) from None


def load_pipeline(args, sample=None, **kwargs):
    """Registrar + RegistrationPipeline from the CLI arguments (--weights, --device, --refine,
    --seeds, --refine-set, --sensor*; ``sample()`` gives the first scan for detection)."""
    from ..registration.pipeline import RegistrationPipeline

    kwargs.setdefault("backend", getattr(args, "backend", "auto"))
    if "sensor" not in kwargs:
        kwargs["sensor"] = sensor_from_args(args, sample)
    reg = load_registrar(args.weights, args.device, **kwargs)
    if reg.lidar is not None:
        print(reg.adapt_to(reg.lidar), file=sys.stderr)
    seeds = tuple(s.strip() for s in str(args.seeds).split(",") if s.strip())
    try:
        return RegistrationPipeline(reg, refine=args.refine,
                                    refine_config=refine_config_from_args(args), seeds=seeds,
                                    odometry=getattr(args, "odometry", "local_map"))
    except ValueError as exc:
        raise CliError(str(exc)) from None


def prepare_sequence_dir(out_root, seq: str, overwrite: bool):
    """The output folders of a converter (bag2kitti, pcd2kitti) writing sequence ``seq``
    under the KITTI-layout root ``out_root`` -> (sequence folder, its velodyne folder, the
    poses file). Refuses a sequence that already holds scans unless ``overwrite``; with it,
    removes the old scans and the old poses (they would not match the new scans).

    Raises:
        CliError: scans there without ``overwrite``, or the folder cannot be written.
    """
    from pathlib import Path

    seq_dir = Path(out_root) / "sequences" / seq
    vel = seq_dir / "velodyne"
    old = sorted(vel.glob("*.bin")) if vel.is_dir() else []
    if old and not overwrite:
        raise CliError(f"{vel} already holds {len(old)} scans (--overwrite replaces them)")
    try:
        vel.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CliError(f"cannot write {out_root}: {exc.strerror or exc}") from None
    for f in old:
        f.unlink()
    pose_file = Path(out_root) / "poses" / f"{seq}.txt"
    if pose_file.is_file():
        pose_file.unlink()
    return seq_dir, vel, pose_file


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
    # run as the package's module (python -m regformer_ros.cli.main): the subcommands raise
    # regformer_ros.cli.main.CliError, not this __main__ module's own copy of the class
    from regformer_ros.cli.main import main as _main
    sys.exit(_main())
