"""``regformer bench``: time the projection, the whole network and the geometric refinement.

Full KITTI resolution (64 x 1792) by default, about 120,000 points per scan, fp32. Warm-up
runs are excluded; the figures are medians over ``--runs``. Runs unchanged on CUDA.

With ``--refine gicp`` (default) it also times the pipeline's geometric half per scan in
odometry, on two consecutive simulated street scans (seed 9090, ``_sim_pair``): GICP
preprocessing of the new scan (the target's is cached, as in odometry), refinement and
verification from the network's and the prior's proposals, and the network with the target's
encoding cached; their sum is the per-scan cost in odometry.
"""
from __future__ import annotations

import argparse
import json
import math
import resource
import statistics
import time

from .main import CliError


def add_arguments(p: argparse.ArgumentParser) -> None:
    from ..refine import REFINE_MODES

    p.add_argument("--device", default="cpu", help="cpu, cuda, cuda:N or auto (default: cpu)")
    p.add_argument("--points", type=int, default=120_000, help="points per scan (default 120000)")
    p.add_argument("--runs", type=int, default=10, help="timed runs (median reported; default 10)")
    p.add_argument("--warmup", type=int, default=3, help="untimed warm-up runs (default 3)")
    p.add_argument("--batch", type=int, default=1, help="pairs per forward pass (default 1)")
    p.add_argument("--sensor", default="kitti", help="sensor preset (default kitti)")
    p.add_argument("--weights", default=None,
                   help="weight file (default: an untrained network; timing does not depend on it)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's)")
    p.add_argument("--amp", action="store_true", help="CUDA only: autocast to fp16")
    p.add_argument("--json", default=None, metavar="FILE", help="also write the figures as JSON")
    p.add_argument("--refine", choices=REFINE_MODES, default="gicp",
                   help="gicp (default): also time the GICP refinement per scan in odometry")
    p.add_argument("--refine-set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a refinement setting (as for regformer run / eval)")


def synthetic_scan(n: int, sensor, seed: int):
    """(n, 3) float32 points of a structured scene (ground + walls + clutter) for timing.

    Beams at the sensor's row elevations, azimuths uniform: the load on projection and network
    is what a real scan of n points gives.
    """
    import numpy as np

    rng = np.random.default_rng(seed)
    rows = rng.integers(0, sensor.height, n)
    el = np.radians(sensor.fov_up_deg - rows * (sensor.fov_up_deg - sensor.fov_down_deg) / (sensor.height - 1))
    az = rng.uniform(-math.pi, math.pi, n)
    h = 1.73
    # ground where the beam looks down, else a wall ring at 8-40 m with clutter
    r_ground = np.where(el < -0.01, h / np.maximum(-np.sin(el), 1e-3), np.inf)
    r_wall = 8.0 + 32.0 * (0.5 + 0.5 * np.sin(3 * az)) + rng.normal(0, 0.5, n)
    r = np.minimum(r_ground, r_wall / np.maximum(np.cos(el), 1e-3))
    r = np.clip(r + rng.normal(0, 0.02, n), 1.0, 70.0)
    pts = np.stack((r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)), 1)
    return pts.astype(np.float32)


def _sim_pair(gap: int = 1):
    """Two simulated street scans ``gap`` frames apart (seed 9090: no training or test seed)."""
    from ..data.simulate import SimConfig, Simulator

    sim = Simulator(SimConfig(seed=9090, frames=20 + gap))
    return sim.scan(10), sim.scan(10 + gap), sim.pair_gt(10, 10 + gap)


def _bench_refine(args, reg, timeit, fig) -> None:
    """Per-scan odometry cost of the pipeline's geometric half, and the network with the
    target's encoding cached; fills ``fig``."""
    import numpy as np

    from ..geometry import euler_to_matrix, make_transform
    from ..pipeline import RegistrationPipeline
    from .main import refine_config_from_args

    pipe = RegistrationPipeline(reg, refine="gicp", refine_config=refine_config_from_args(args))
    tgt_pts, src_pts, gt = _sim_pair()
    target = pipe.admit(tgt_pts)
    pipe._preprocess([target])
    pipe._encode([target])
    source = pipe.admit(src_pts)
    refiner = pipe.refiner

    def preprocess():
        refiner.preprocess(source.points)

    def network_cached():
        source.encoding = None
        pipe._encode([source])
        reg.register_encoded(source.encoding, target.encoding)

    source.geometry = refiner.preprocess(source.points)
    levels = reg.register_encoded(pipe.registrar.encode([source.points])[0], target.encoding)
    # the odometry proposals: network levels, a constant-velocity prior (here: 5 cm and
    # 0.2 deg off the truth), the identity
    prior = gt @ make_transform(euler_to_matrix(0.0, 0.0, math.radians(0.2)), [0.05, 0.0, 0.0])
    seeds = ([(f"net{3 - k}", levels[k]) for k in (3, 2, 1, 0)]
             + [("prior", prior), ("identity", np.eye(4))])
    res = refiner.refine(source.geometry, target.geometry, seeds)

    def refine():
        refiner.refine(source.geometry, target.geometry, seeds)

    pre_ms = timeit(preprocess, args.runs, args.warmup)
    ref_ms = timeit(refine, args.runs, args.warmup)
    net_ms = timeit(network_cached, args.runs, args.warmup)
    fig["refine_preprocess_ms_per_scan"] = statistics.median(pre_ms)
    fig["refine_ms_per_pair"] = statistics.median(ref_ms)
    fig["refine_ms_per_scan_odometry"] = fig["refine_preprocess_ms_per_scan"] + fig["refine_ms_per_pair"]
    fig["network_cached_ms_per_scan"] = statistics.median(net_ms)
    fig["odometry_ms_per_scan"] = fig["refine_ms_per_scan_odometry"] + fig["network_cached_ms_per_scan"]
    fig["refine_candidates"] = len(res.candidates)
    fig["refine_accepted"] = bool(res.accepted)
    fig["refine_fine_points"] = len(source.geometry)


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def run(args) -> int:
    import numpy as np
    import torch

    from ..geometry import euler_to_matrix
    from ..model.projection import project
    from ..protocol import sensor_preset
    from ..registrar import Registrar, WeightsError, resolve_device

    if args.points < 1000 or args.runs < 1 or args.batch < 1 or args.warmup < 0:
        raise CliError("--points must be >= 1000, --runs and --batch >= 1, --warmup >= 0")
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
        reg = Registrar.load(args.weights, device=str(device), sensor=sensor)
    except WeightsError as exc:
        raise CliError(str(exc)) from None
    model = reg.model
    tgt = synthetic_scan(args.points, sensor, 0)
    T = np.eye(4)
    T[:3, :3] = euler_to_matrix(0.01, -0.01, 0.2)
    T[:3, 3] = (2.0, 0.3, 0.05)
    src = (tgt @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    s = torch.from_numpy(src).to(device).unsqueeze(0).repeat(args.batch, 1, 1)
    t = torch.from_numpy(tgt).to(device).unsqueeze(0).repeat(args.batch, 1, 1)

    def sync():
        if device.type == "cuda":
            torch.cuda.synchronize(device)

    def timeit(fn, runs, warmup):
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

    rss_before = _peak_rss_mb()
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    with torch.inference_mode():
        proj_ms = timeit(lambda: project(s[:1], sensor), args.runs, args.warmup)
        ctx = torch.autocast("cuda", dtype=torch.float16) if args.amp else torch.autocast("cpu", enabled=False)
        with ctx:
            net_ms = timeit(lambda: model(s, t), args.runs, args.warmup)
    if args.refine == "gicp":
        try:
            _bench_refine(args, reg, timeit, fig_refine := {})
        except ImportError as exc:
            raise CliError(f"--refine gicp needs small_gicp: {exc}") from None
    else:
        fig_refine = {}
    per_pair = statistics.median(net_ms) / args.batch
    fig = {
        "device": str(device) + (f" ({torch.cuda.get_device_name(device)})" if device.type == "cuda" else ""),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "sensor": f"{args.sensor} {sensor.height}x{sensor.width}",
        "points_per_scan": args.points,
        "batch": args.batch,
        "runs": args.runs,
        "projection_ms_per_scan": statistics.median(proj_ms),
        "network_ms_per_pair": per_pair,
        "network_ms_min": min(net_ms) / args.batch,
        "ms_per_1000_points": per_pair / (args.points / 1000.0),
        "parameters": model.num_parameters(),
        "precision": "fp16 autocast" if args.amp else "fp32",
    }
    fig.update(fig_refine)
    if device.type == "cuda":
        fig["peak_gpu_memory_mb"] = torch.cuda.max_memory_allocated(device) / 2 ** 20
    fig["peak_rss_mb"] = _peak_rss_mb()
    fig["peak_rss_before_mb"] = rss_before
    print(f"regformer bench  device={fig['device']}  torch={fig['torch']}  threads={fig['threads']}  "
          f"sensor={fig['sensor']}  {fig['precision']}")
    print(f"  points per scan       {args.points}")
    print(f"  projection            {fig['projection_ms_per_scan']:8.2f} ms per scan (median of {args.runs})")
    print(f"  whole network         {per_pair:8.2f} ms per pair (median of {args.runs}, batch {args.batch}; min {fig['network_ms_min']:.2f})")
    print(f"  per 1,000 points      {fig['ms_per_1000_points']:8.3f} ms")
    if fig_refine:
        print(f"  per scan in odometry (simulated street, {fig['refine_fine_points']} fine voxels; "
              f"target's encoding and GICP preprocessing cached):")
        print(f"    network, target cached {fig['network_cached_ms_per_scan']:8.2f} ms")
        print(f"    GICP preprocessing     {fig['refine_preprocess_ms_per_scan']:8.2f} ms")
        print(f"    GICP refine + verify   {fig['refine_ms_per_pair']:8.2f} ms "
              f"({fig['refine_candidates']} candidate(s), accepted: {fig['refine_accepted']})")
        print(f"    refinement total       {fig['refine_ms_per_scan_odometry']:8.2f} ms")
        print(f"    network + refinement   {fig['odometry_ms_per_scan']:8.2f} ms")
    print(f"  parameters            {fig['parameters']:,}")
    if "peak_gpu_memory_mb" in fig:
        print(f"  peak GPU memory       {fig['peak_gpu_memory_mb']:8.1f} MB")
    print(f"  peak RSS              {fig['peak_rss_mb']:8.1f} MB (process, incl. {rss_before:.0f} MB before the timed runs)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(fig, f, indent=2)
    return 0
