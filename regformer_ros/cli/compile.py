"""``regformer compile``: build the AOTInductor-compiled network once
(``regformer_ros.registration.compiled``).

    regformer compile                       # shipped weights, KITTI sensor, CPU
    regformer compile --weights run/best.pt --sensor kitti --device cuda
    regformer compile --sensor auto --bag my_drive     # the LiDAR the node will detect there

The artifact goes to the cache (``--cache-dir``, default ``$REGFORMER_CACHE`` or
``~/.cache/regformer_ros``), keyed by weights, sensor, torch version and device; the node,
``regformer run`` / ``eval`` / ``bench`` / ``demo`` pick it up by themselves (``--backend auto``).
After building, the compiled graphs are checked against eager PyTorch and both are timed.
"""
from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

from .main import CliError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--weights", default="default", help="weight file (default: shipped weights)")
    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default cpu)")
    from ..protocol import SENSOR_PRESETS
    p.add_argument("--sensor", default=None, choices=["auto", *sorted(SENSOR_PRESETS)],
                   metavar="NAME",
                   help="the LiDAR the node will see: a preset (the node logs the one it "
                        "detected), or auto with --bag: detected from the bag's first clouds "
                        "as the node detects it (a vote over 3; a LiDAR that matches no "
                        "preset gets its own geometry); the network is compiled for its "
                        "image, the trained size over that sensor's FOV (default: the "
                        "weights' own)")
    p.add_argument("--bag", default=None, metavar="BAG",
                   help="with --sensor auto: a rosbag2 recording of the LiDAR")
    p.add_argument("--topic", default="/points", help="the bag's PointCloud2 topic (--bag)")
    p.add_argument("--cache-dir", default=None,
                   help="artifact cache (default $REGFORMER_CACHE or ~/.cache/regformer_ros)")
    p.add_argument("--force", action="store_true", help="rebuild even if an artifact exists")
    p.add_argument("--runs", type=int, default=10,
                   help="timed runs of the eager / compiled comparison (0 skips it; default 10)")


def bag_sensor(bag, topic: str):
    """--sensor auto: the LiDAR geometry the node would detect from ``bag``'s first clouds
    on ``topic`` (``sensors.detect_over``: the same clouds, fields and vote) -> SensorConfig;
    one line says what was found. Raises ValueError (CliError for a bad bag)."""
    import sys
    from itertools import islice

    from ..data.bag import BagError, iter_bag_messages
    from ..sensors import DETECT_TRIES, detect_cloud_msg, detect_over

    if not bag:
        raise ValueError("--sensor auto needs --bag BAG (a recording of the LiDAR)")
    try:
        msgs = [m.msg for m in islice(iter_bag_messages(bag, [topic]), DETECT_TRIES)
                if m.msg is not None]
        found, note, n = detect_over(msgs, detect=detect_cloud_msg)
    except BagError as exc:
        raise CliError(str(exc)) from None
    print(f"[compile] sensor detected from {n} cloud{'s' if n > 1 else ''} of {bag}: "
          f"{found.describe()}" + (f" ({note})" if note else ""), file=sys.stderr)
    return found.geometry


def run(args) -> int:
    import torch

    from ..registration import compiled as aot
    from ..model.projection import project
    from ..protocol import sensor_preset
    from .bench import time_ms
    from .main import load_registrar

    try:
        sensor = (bag_sensor(args.bag, args.topic) if args.sensor == "auto" else
                  sensor_preset(args.sensor) if args.sensor else None)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    reg = load_registrar(args.weights, args.device, sensor=sensor, backend="eager")
    cache = Path(args.cache_dir) if args.cache_dir else None
    t0 = time.perf_counter()
    try:
        out = aot.build(reg.model, reg.device, cache, force=args.force)
        net = aot.load(reg.model, reg.device, cache)
    except aot.CompiledError as exc:
        raise CliError(str(exc)) from None
    print(f"[compile] {out} ({time.perf_counter() - t0:.0f} s); loads in {net.load_s:.1f} s; "
          f"matches eager PyTorch to {net.verify_diff:.1e} (tolerance {aot.VERIFY_TOLERANCE:g})")
    if args.runs > 0:
        img_s, m_s, img_t, m_t = aot.example_images(reg.model, reg.device)
        pts, _ = aot.example_points(reg.model, reg.device)
        model = reg.model

        def timed(fn):
            return statistics.median(time_ms(fn, args.runs, 2, reg.device))

        with torch.inference_mode():
            es, et = model.encoder(img_s, m_s), model.encoder(img_t, m_t)
            cs, ct = net.encode_images(img_s, m_s), net.encode_images(img_t, m_t)
            rows = [("projection (60k points)", timed(lambda: project(pts, model.cfg.sensor)),
                     timed(lambda: net.project(pts, model.cfg.sensor))),
                    ("encoder (one scan)", timed(lambda: model.encoder(img_s, m_s)),
                     timed(lambda: net.encode_images(img_s, m_s))),
                    ("BAT + heads (pair)", timed(lambda: model.forward_features(es, et)),
                     timed(lambda: net.pair(cs, ct)))]
        print(f"[compile] median of {args.runs}, threads {torch.get_num_threads()}:"
              f"{'eager':>12s} {'compiled':>10s}")
        for name, e, c in rows:
            print(f"[compile]   {name:24s} {e:8.2f} ms {c:8.2f} ms  ({e / c:.2f}x)")
    return 0
