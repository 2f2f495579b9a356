"""``regformer simulate``: write a synthetic KITTI-layout LiDAR sequence with ground truth.

Example::

    regformer simulate /tmp/sim --seq 00 --frames 200 --seed 1
    regformer simulate /tmp/sim --seq 01 --sensor nuscenes --columns 1024
    regformer simulate /tmp/sim --seq 02 --seed 7 --scene random --randomize
"""
from __future__ import annotations

import argparse
import time

from .main import CliError

_DEFAULT_SENSOR = "kitti"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from ..data.simulate import SCENES
    from ..protocol import SENSOR_PRESETS

    defaults = _defaults()
    parser.add_argument("out_root", metavar="OUT_ROOT",
                        help="dataset root; writes OUT_ROOT/sequences/XX and OUT_ROOT/poses/XX.txt")
    parser.add_argument("--seq", default="00", help="sequence id, one or two digits (default: 00)")
    parser.add_argument("--frames", type=int, default=defaults["frames"],
                        help="number of scans (default: %(default)s)")
    parser.add_argument("--seed", type=int, default=defaults["seed"],
                        help="scene, drive and noise seed (default: %(default)s)")
    g = parser.add_argument_group("sensor (defaults: the --sensor preset)")
    g.add_argument("--sensor", default=_DEFAULT_SENSOR, choices=sorted(SENSOR_PRESETS),
                   help=f"sensor preset of regformer_ros.protocol.SENSOR_PRESETS (default: "
                        f"{_DEFAULT_SENSOR}: {_describe(SENSOR_PRESETS[_DEFAULT_SENSOR])})")
    g.add_argument("--beams", type=int, default=None, help="number of beams (rows)")
    g.add_argument("--fov-up", type=float, default=None, help="top of the vertical FOV, degrees")
    g.add_argument("--fov-down", type=float, default=None,
                   help="bottom of the vertical FOV, degrees")
    g.add_argument("--columns", type=int, default=None, help="columns (firings) per revolution")
    g.add_argument("--beam-profile", default=None, metavar="A|hdl64e",
                   help="beam elevation spacing: a number in (0, 1] (1 = uniform; default 0.6 "
                        "for 64 beams, else 1) or hdl64e (the real HDL-64E S2 laser table)")
    s = parser.add_argument_group("simulation")
    s.add_argument("--scene", default="street", choices=list(SCENES) + ["random"],
                   help="world layout: street (the original city street), canyon, grid, suburb, "
                        "open, or random (one per seed) (default: %(default)s)")
    s.add_argument("--randomize", action="store_true",
                   help="domain randomisation: draw range noise, dropouts, beam table, mount "
                        "height and tilt, terrain, intensity falloff, drive dynamics and traffic "
                        "from the seed (replacing the values given here)")
    s.add_argument("--noise-std", type=float, default=defaults["noise_std"],
                   help="Gaussian range noise, metres (default: %(default)s)")
    s.add_argument("--dropout", type=float, default=defaults["dropout"],
                   help="fraction of returns dropped at random (default: %(default)s)")
    s.add_argument("--beam-dropout", type=float, default=defaults["beam_dropout"],
                   help="chance per beam and scan that a whole laser returns nothing "
                        "(default: %(default)s)")
    s.add_argument("--max-range", type=float, default=defaults["max_range"],
                   help="no return beyond this range, metres (default: %(default)s)")
    s.add_argument("--speed-min", type=float, default=defaults["speed_min"],
                   help="ego speed minimum, m/s (default: %(default)s)")
    s.add_argument("--speed-max", type=float, default=defaults["speed_max"],
                   help="ego speed maximum, m/s (default: %(default)s)")
    parser.add_argument("--overwrite", action="store_true",
                        help="replace the scans of an existing sequence")
    parser.add_argument("--quiet", action="store_true", help="no progress bar or summary")


def _describe(sensor) -> str:
    return (f"{sensor.height} beams, {sensor.width} columns, "
            f"{sensor.fov_up_deg:+g} to {sensor.fov_down_deg:+g} deg")


def _defaults() -> dict:
    from ..data.simulate import SimConfig

    c = SimConfig()
    return {k: getattr(c, k) for k in
            ("frames", "seed", "noise_std", "dropout", "beam_dropout", "max_range", "speed_min",
             "speed_max")}


def run(args: argparse.Namespace) -> int:
    from ..data.simulate import SimConfig, normalize_seq, simulate_sequence
    from ..protocol import sensor_preset

    try:
        seq = normalize_seq(args.seq)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if args.frames < 1:
        raise CliError(f"--frames must be >= 1, got {args.frames}")
    if args.beams is not None and args.beams < 2:
        raise CliError(f"--beams must be >= 2, got {args.beams}")
    if args.columns is not None and args.columns < 8:
        raise CliError(f"--columns must be >= 8, got {args.columns}")
    profile = args.beam_profile
    if profile is not None and profile != "hdl64e":
        try:
            profile = float(profile)
        except ValueError:
            raise CliError(f"--beam-profile must be a number in (0, 1] or hdl64e, got "
                           f"{args.beam_profile!r}") from None
    try:
        sensor = sensor_preset(args.sensor, height=args.beams, width=args.columns,
                               fov_up_deg=args.fov_up, fov_down_deg=args.fov_down)
        config = SimConfig(seed=args.seed, frames=args.frames, sensor=sensor,
                           noise_std=args.noise_std, dropout=args.dropout, max_range=args.max_range,
                           speed_min=args.speed_min, speed_max=args.speed_max,
                           beam_profile=profile, beam_dropout=args.beam_dropout,
                           scene=args.scene, randomize=args.randomize)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    t0 = time.perf_counter()
    try:
        seq_dir = simulate_sequence(args.out_root, seq, config, progress=not args.quiet,
                                    overwrite=args.overwrite)
    except (FileExistsError, NotADirectoryError, ValueError) as exc:
        raise CliError(str(exc)) from None
    except OSError as exc:
        raise CliError(f"cannot write {args.out_root}: {exc.strerror or exc}") from None
    dt = time.perf_counter() - t0
    if not args.quiet:
        print(f"wrote {config.frames} scans ({sensor.height} x {sensor.width} rays, scene "
              f"{config.scene}{', randomised' if config.randomize else ''}) to {seq_dir} "
              f"in {dt:.1f} s ({dt / config.frames:.3f} s/frame); settings in "
              f"{seq_dir / 'sim.json'}")
    return 0
