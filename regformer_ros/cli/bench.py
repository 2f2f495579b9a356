"""``regformer bench``: time every stage of the network and the refinement.

1. The network on a synthetic full-resolution pair (KITTI 64 x 1792 by default, about 120,000
   points per scan, fp32): projection, encoder, BAT + heads, the whole network per pair, with
   the backend in use (``--backend``: compiled if built, else eager).
2. The node's two lanes, on its own path over a simulated street sequence (seed 9090, no
   training or test seed), every gap-1 pair through the network lane: the tracking lane per
   scan (PointCloud2 decode, clean, deskew, GICP preprocessing, the map alignment and its
   check, the map insertion) and the network lane per pair (projection, encoder of the new
   scan, BAT + heads, the coarse cloud, GICP refine + verify). In the node they run beside
   each other (the network lane in its own process): this times each on its own.
3. Peak RSS of the process.

Warm-up runs are excluded; figures are medians. Runs unchanged on CUDA (``--amp fp16|bf16``
adds an eager batched forward under autocast).
"""
from __future__ import annotations

import argparse
import json
import resource
import statistics
import time
from typing import List

from ..data.simulate import synthetic_scan  # noqa: F401 (re-exported)
from .main import CliError


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..registration.compiled import BACKENDS
    from ..registration.refine import REFINE_MODES

    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default: cpu)")
    p.add_argument("--points", type=int, default=120_000, help="points per scan (default 120000)")
    p.add_argument("--runs", type=int, default=10, help="timed runs (median reported; default 10)")
    p.add_argument("--warmup", type=int, default=3, help="untimed warm-up runs (default 3)")
    p.add_argument("--batch", type=int, default=1, help="pairs per forward pass (default 1)")
    from ..protocol import SENSOR_PRESETS
    p.add_argument("--sensor", default="kitti", choices=sorted(SENSOR_PRESETS), metavar="NAME",
                   help="the LiDAR whose scans are synthesised and registered (a preset: "
                        f"{', '.join(sorted(SENSOR_PRESETS))}; default kitti); the network sees "
                        "it in its trained image size over the sensor's FOV, as in the node")
    p.add_argument("--weights", default="default",
                   help="weight file (default: the shipped weights; 'untrained' for a seeded "
                        "untrained network)")
    p.add_argument("--backend", choices=BACKENDS, default="auto",
                   help="auto (default): the compiled network if built, else eager; aoti: build "
                        "it if missing; eager: plain PyTorch")
    p.add_argument("--scans", type=int, default=20,
                   help="scans timed in the odometry loop (default 20)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--amp", choices=("fp16", "bf16"), default=None,
                   help="CUDA only: also time the eager batched forward under autocast")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.add_argument("--refine", choices=REFINE_MODES, default="gicp",
                   help="refinement in the odometry loop: gicp (default) or none")
    p.add_argument("--refine-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a refinement setting (as for regformer run / eval)")
    p.add_argument("--kitti", default=None, metavar="ROOT",
                   help="run the odometry part over this KITTI-layout sequence's scans (real "
                        "scans: e.g. ../shared/data/kitti00_frames0-5) instead of the "
                        "simulated street")
    p.add_argument("--seq", default="00", help="sequence of --kitti (default 00)")


def _sim_pair(gap: int = 1):
    """Two simulated street scans ``gap`` frames apart (seed 9090: no training or test seed)."""
    from ..data.simulate import SimConfig, Simulator

    sim = Simulator(SimConfig(seed=9090, frames=20 + gap))
    return sim.scan(10), sim.scan(10 + gap), sim.pair_gt(10, 10 + gap)


#: Stages of one scan in odometry, in order: (key, label). scan_ms is their sum.
#: the tracking lane's stages per scan, then the network lane's per gap pair
TRACKING_STAGES = (
    ("decode_ms", "decode PointCloud2"), ("clean_ms", "clean (admit)"),
    ("deskew_ms", "deskew"), ("track_preprocess_ms", "GICP preprocessing"),
    ("track_ms", "map alignment + check"), ("map_ms", "local map insert"),
)
LANE_STAGES = (
    ("projection_ms", "projection"), ("encoder_ms", "encoder"),
    ("bat_heads_ms", "BAT + heads"), ("refine_preprocess_ms", "GICP preprocessing"),
    ("refine_ms", "GICP refine + verify"),
)


def bench_odometry(reg, refine: str, refine_config, scans: int, warmup: int,
                   seed: int = 9090, kitti=None) -> dict:
    """Run the node's two lanes over a simulated street sequence, every gap-1 pair through
    the network lane (``network`` every_pair) -> stage medians (ms).

    Each scan goes through what the node's tracking lane does with it: encoded as a
    PointCloud2 (xyz + intensity, 10 Hz stamps), decoded, admitted, then ``Odometry.process``
    (deskew, GICP preprocessing of the fine cloud, the map alignment and its check, the map
    insertion); its pair then through the network lane (``NetworkLane.register``: projection,
    encoder for the new scan, BAT + heads, the coarse cloud, GICP refine + verify). Keys
    ``track_scan_ms`` (the tracking lane's whole scan) and ``pair_ms`` (the network lane's whole
    pair). The first ``warmup`` pairs are not counted. ``kitti`` (a
    ``data.kitti.KittiSequence``) replaces the simulated street by its first scans.
    """
    import numpy as np

    from ..data.simulate import SimConfig, Simulator
    from ..odometry.lanes import NetworkLane
    from ..odometry.odometry import Odometry
    from ..registration.pipeline import RegistrationPipeline
    from ..ros.pointcloud2 import decode_scan, encode

    n = scans + warmup + 1
    if kitti is not None:
        if len(kitti) < warmup + 2:
            raise CliError(f"--kitti: {len(kitti)} scans, fewer than the {warmup + 2} needed")
        msgs = [encode(kitti.scan(i), "velodyne", stamp=int(i * 1e8))
                for i in range(min(n, len(kitti)))]
    else:
        sim = Simulator(SimConfig(seed=seed, frames=n))
        msgs = [encode(sim.scan(i), "velodyne", stamp=int(i * 1e8)) for i in range(n)]
    pipe = RegistrationPipeline(reg, refine=refine, refine_config=refine_config)
    odo = Odometry(pipe, gap=1)
    lane = NetworkLane(pipe)
    rows, accepted, published = [], 0, 0
    for i, msg in enumerate(msgs):
        t0 = time.perf_counter()
        dec = decode_scan(msg)
        t1 = time.perf_counter()
        scan = pipe.admit(dec.xyz, int(i * 1e8), "velodyne", times=dec.times)
        t2 = time.perf_counter()
        step = odo.process(scan, int(i * 1e8), "velodyne")
        t3 = time.perf_counter()
        pair = odo.apply(step.job, lane.register(step.job)) if step.job is not None else None
        t4 = time.perf_counter()
        if i <= warmup:  # scan 0 has no pair; then the warm-up pairs
            continue
        accepted += bool(step.accepted)
        published += bool(pair is not None and pair.accepted)
        rows.append({"decode_ms": (t1 - t0) * 1e3, "clean_ms": (t2 - t1) * 1e3,
                     **step.stage_ms(), "track_scan_ms": (t3 - t0) * 1e3,
                     **(pair.stage_ms() if pair is not None else {}),
                     "pair_ms": (t4 - t3) * 1e3})
    fig = {k: float(np.median([r.get(k, 0.0) for r in rows])) for k in rows[0]}
    fig["track_scan_ms_p90"] = float(np.percentile([r["track_scan_ms"] for r in rows], 90))
    fig["scans"] = len(rows)
    fig["accepted"] = accepted
    fig["pairs_published"] = published
    fig["points_per_scan"] = float(np.median([len(m.data) // m.point_step for m in msgs]))
    return fig


def time_ms(fn, runs: int, warmup: int, device=None) -> List[float]:
    """Call ``fn`` ``warmup`` times untimed, then ``runs`` times -> wall ms of each call
    (synchronised on a CUDA ``device``, so the GPU's work is inside the time)."""
    import torch

    def sync():
        if device is not None and device.type == "cuda":
            torch.cuda.synchronize(device)

    for _ in range(warmup):
        fn()
    sync()
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        fn()
        sync()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(args) -> int:
    """The network's stages on a synthetic pair, then both lanes per scan / pair in odometry
    -> the printout and ``--json``."""
    import torch

    if (args.points < 1000 or args.runs < 1 or args.batch < 1 or args.warmup < 0
            or args.scans < 1):
        raise CliError("--points must be >= 1000, --runs, --scans and --batch >= 1, --warmup >= 0")
    reg, sensor, device = _load(args)
    rss_before = _peak_rss_mb()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    times = _time_network(reg, sensor, device, args)
    fig = _figures(args, reg, sensor, device, times, _bench_lanes(args, reg))
    fig["peak_rss_before_mb"] = rss_before
    _print_bench(args, fig)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(fig, f, indent=2)
    return 0


def _load(args):
    """-> (registrar, sensor geometry, torch device) as the options ask (CliError if not)."""
    import torch

    from ..protocol import sensor_preset
    from ..registration.compiled import CompiledError
    from ..registration.registrar import Registrar, WeightsError, resolve_device

    try:
        sensor = sensor_preset(args.sensor)
        device = resolve_device(args.device)
    except (ValueError, RuntimeError) as exc:
        raise CliError(str(exc)) from None
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.amp and device.type != "cuda":
        raise CliError("--amp needs a CUDA device")
    try:
        reg = Registrar.load(args.weights, device=str(device), sensor=sensor, backend=args.backend)
    except (WeightsError, CompiledError) as exc:
        raise CliError(str(exc)) from None
    return reg, sensor, device


def _time_network(reg, sensor, device, args) -> dict:
    """Milliseconds (lists of ``--runs``) of the projection, the encoder, BAT + heads, the
    whole network on a synthetic pair, and (``--batch`` / ``--amp``) an eager batch."""
    import numpy as np
    import torch

    from ..geometry import euler_to_matrix
    from ..model.projection import project

    tgt = synthetic_scan(args.points, sensor, 0)
    T = np.eye(4)
    T[:3, :3] = euler_to_matrix(0.01, -0.01, 0.2)
    T[:3, 3] = (2.0, 0.3, 0.05)
    src = (tgt @ T[:3, :3].T + T[:3, 3]).astype(np.float32)

    def timeit(fn):
        return time_ms(fn, args.runs, args.warmup, device)

    s1 = torch.from_numpy(src).to(device).unsqueeze(0)
    out = {"batched": None}
    with torch.inference_mode():
        proj = reg.compiled.project if reg.compiled is not None else project
        out["proj"] = timeit(lambda: proj(s1, sensor))
        out["enc"] = timeit(lambda: reg.encode([src]))
        es, et = reg.encode([src])[0], reg.encode([tgt])[0]
        out["pair"] = timeit(lambda: reg.register_encoded(es, et))
        out["net"] = timeit(lambda: reg.register_encoded(*reg.encode([src, tgt])))
        if args.batch > 1 or args.amp:   # eager batched forward (GPU throughput)
            s = s1.repeat(args.batch, 1, 1)
            t = torch.from_numpy(tgt).to(device).unsqueeze(0).repeat(args.batch, 1, 1)
            ctx = (torch.autocast("cuda", dtype=torch.bfloat16 if args.amp == "bf16" else torch.float16)
                   if args.amp else torch.autocast("cpu", enabled=False))
            with ctx:
                out["batched"] = timeit(lambda: reg.model(s, t))
    return out


def _bench_lanes(args, reg) -> dict:
    """Both lanes in odometry over ``--scans`` scans (a simulated street, or ``--kitti``)."""
    from .main import refine_config_from_args

    kitti = None
    if args.kitti:
        from ..data.kitti import KittiFormatError, KittiSequence
        try:
            kitti = KittiSequence(args.kitti, args.seq)
        except KittiFormatError as exc:
            raise CliError(str(exc)) from None
    return bench_odometry(reg, args.refine, refine_config_from_args(args), args.scans,
                          max(args.warmup, 1), kitti=kitti)


def _figures(args, reg, sensor, device, times: dict, odo: dict) -> dict:
    """The timings as the figures printed and written (medians, per scan / pair)."""
    import torch

    med = statistics.median
    fig = {
        "device": str(device) + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "backend": reg.backend,
        "sensor": f"{args.sensor} {sensor.height}x{sensor.width}",
        "points_per_scan": args.points,
        "runs": args.runs,
        "projection_ms_per_scan": med(times["proj"]),
        "encoder_ms_per_scan": med(times["enc"]) - med(times["proj"]),
        "bat_heads_ms_per_pair": med(times["pair"]),
        "network_ms_per_pair": med(times["net"]),
        "network_ms_min": min(times["net"]),
        "parameters": reg.model.num_parameters(),
        "precision": f"{args.amp} autocast" if args.amp else "fp32",
        "refine": args.refine,
        "odometry": odo,
    }
    if times["batched"] is not None:
        fig["batch"] = args.batch
        fig["batched_network_ms_per_pair"] = med(times["batched"]) / args.batch
    if device.type == "cuda":
        fig["peak_gpu_memory_mb"] = torch.cuda.max_memory_allocated(device) / 2 ** 20
    fig["peak_rss_mb"] = _peak_rss_mb()
    return fig


def _print_bench(args, fig: dict) -> None:
    odo = fig["odometry"]
    print(f"regformer bench  device={fig['device']}  torch={fig['torch']}  threads={fig['threads']}  "
          f"backend={fig['backend']}  sensor={fig['sensor']}  {fig['precision']}")
    print(f"  network on a synthetic pair ({args.points} points per scan; median of {args.runs}):")
    print(f"    projection             {fig['projection_ms_per_scan']:8.2f} ms per scan")
    print(f"    encoder                {fig['encoder_ms_per_scan']:8.2f} ms per scan")
    print(f"    BAT + heads            {fig['bat_heads_ms_per_pair']:8.2f} ms per pair")
    print(f"    whole network          {fig['network_ms_per_pair']:8.2f} ms per pair, both scans "
          f"encoded (min {fig['network_ms_min']:.2f})")
    if "batched_network_ms_per_pair" in fig:
        print(f"    eager batch {args.batch:<3d}        {fig['batched_network_ms_per_pair']:8.2f} ms per pair "
              f"({fig['precision']})")
    where = f"{args.kitti} seq {args.seq}" if args.kitti else "simulated street"
    print(f"  the tracking lane per scan (node path, {where}, {odo['points_per_scan']:.0f} "
          f"points; median of {odo['scans']} scans, {odo['accepted']} verified):")
    for key, label in TRACKING_STAGES:
        print(f"    {label:22s} {odo[key]:8.2f} ms")
    print(f"    whole scan             {odo['track_scan_ms']:8.2f} ms (p90 "
          f"{odo['track_scan_ms_p90']:.2f})")
    print(f"  the network lane per gap-1 pair (refine {args.refine}; {odo['pairs_published']} "
          "published):")
    for key, label in LANE_STAGES:
        print(f"    {label:22s} {odo.get(key, 0.0):8.2f} ms")
    print(f"    whole pair             {odo['pair_ms']:8.2f} ms (the node runs it beside the "
          "tracking lane, in its own process)")
    print(f"  parameters            {fig['parameters']:,}")
    if "peak_gpu_memory_mb" in fig:
        print(f"  peak GPU memory       {fig['peak_gpu_memory_mb']:8.1f} MB")
    print(f"  peak RSS              {fig['peak_rss_mb']:8.1f} MB (process, incl. "
          f"{fig['peak_rss_before_mb']:.0f} MB before the timed runs)")
