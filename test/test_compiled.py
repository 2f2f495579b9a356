"""The AOTInductor-compiled network (regformer_ros.registration.compiled) against eager PyTorch.

One build of the shipped weights at the KITTI sensor (about 1.5 minutes on 2 cores), into a
temporary cache, shared by the module. Every path must give the same transforms within 1e-4:
the network's four levels on real KITTI scans (synthetic street pairs where they are absent)
and the whole pipeline's (network + GICP) odometry.
"""
import shutil
from pathlib import Path

import numpy as np
import pytest

from regformer_ros.registration import compiled as aot
from regformer_ros.data.kitti import KittiSequence
from regformer_ros.data.simulate import SimConfig, Simulator
from regformer_ros.odometry.odometry import Odometry
from regformer_ros.registration.pipeline import RegistrationPipeline, clean_points
from regformer_ros.registration.registrar import Registrar

REPO = Path(__file__).resolve().parents[1]
REAL = REPO.parent / "shared" / "data" / "kitti00_frames0-5"
# AOTInductor compiles C++: without a compiler the product runs eager (test_auto_without_...)
needs_cxx = pytest.mark.skipif(not any(shutil.which(c) for c in ("g++", "c++", "clang++")),
                               reason="no C++ compiler for AOTInductor on this machine")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    import torch

    torch.set_num_threads(2)
    root = tmp_path_factory.mktemp("compiled_cache")
    reg = Registrar.load("default", backend="eager")
    aot.build(reg.model, reg.device, root, progress=lambda text: None)
    return root


@pytest.fixture(scope="module")
def scans():
    """Six scans (N, 3) float32 in sequence: the real KITTI frames, else a simulated street."""
    if (REAL / "sequences" / "00").is_dir():
        seq = KittiSequence(REAL, "00")
        return [clean_points(seq.scan(i), 100) for i in range(len(seq))]
    sim = Simulator(SimConfig(seed=5601, frames=6))
    return [clean_points(sim.scan(i), 100) for i in range(6)]


@needs_cxx
def test_compiled_network_matches_eager_on_real_pairs(cache, scans):
    eager = Registrar.load("default", backend="eager")
    fast = Registrar.load("default", backend="auto", compiled_dir=cache)
    assert eager.backend == "eager" and fast.backend == "aoti", fast.backend_note
    assert "AOTInductor" in fast.backend_note and "matches eager" in fast.backend_note
    for src, tgt in ((scans[1], scans[0]), (scans[5], scans[0]), (scans[3], scans[2])):
        a = eager.register_encoded(*eager.encode([src, tgt]))
        b = fast.register_encoded(*fast.encode([src, tgt]))
        assert a.shape == b.shape == (4, 4, 4)
        assert np.abs(a - b).max() < aot.VERIFY_TOLERANCE, np.abs(a - b).max()
        # not a trivially equal pair: the network moved away from the identity
        assert np.linalg.norm(a[-1][:3, 3]) > 0.1
    assert fast.timing["encoder_ms"] > 0 and fast.timing["pair_ms"] > 0


@needs_cxx
def test_the_compiled_network_runs_without_holding_the_gil(cache, scans):
    """The no-GIL runner (registration.nogil) is built with the artifact and used: another
    Python thread, woken just before the pair graph starts, runs while it is still running
    (the plain AOTInductor runner holds the GIL for the whole pass, 100+ ms)."""
    import threading
    import time

    fast = Registrar.load("default", backend="auto", compiled_dir=cache)
    assert fast.compiled is not None and fast.compiled.releases_gil, fast.backend_note
    assert "without holding the GIL" in fast.backend_note
    es, et = fast.encode([scans[1], scans[0]])
    fast.register_encoded(es, et)               # warm
    go, ran = threading.Event(), []
    t = threading.Thread(target=lambda: (go.wait(), ran.append(time.perf_counter())))
    t.start()
    time.sleep(0.05)
    go.set()                                    # the thread needs the GIL to record its time
    t0 = time.perf_counter()
    fast.register_encoded(es, et)
    t1 = time.perf_counter()
    t.join()
    assert t1 - t0 > 0.02, "the pair graph took too little time to tell"
    assert ran and ran[0] < t1, (ran, t0, t1)


@needs_cxx
def test_compiled_pipeline_odometry_matches_eager(cache, scans):
    """Both lanes, every pair through the network lane: the same network levels and the same
    published pairs from both backends."""
    from regformer_ros.odometry.lanes import NetworkLane

    levels, rel = [], []
    for backend in ("eager", "aoti"):
        reg = Registrar.load("default", backend=backend, compiled_dir=cache)
        assert reg.backend == backend
        pipe = RegistrationPipeline(reg)
        odo, lane = Odometry(pipe, gap=1), NetworkLane(pipe)
        pairs = []
        for i, p in enumerate(scans):
            step = odo.process(p, int(i * 1e8) + 1, "velodyne")
            assert step.accepted
            if step.job is not None:
                pairs.append(odo.apply(step.job, lane.register(step.job)))
        assert pairs and all(p.accepted for p in pairs)
        levels.append(np.stack([p.estimate.levels for p in pairs]))
        rel.append(np.stack([p.relative_lidar for p in pairs]))
        split = pairs[-1].estimate.network_split
        assert split["encoder_ms"] > 0 and split["pair_ms"] > 0
    assert np.abs(levels[0] - levels[1]).max() < aot.VERIFY_TOLERANCE
    # GICP refines both from (nearly) the same proposals: the same verified poses
    assert np.abs(rel[0] - rel[1]).max() < 1e-3


def test_auto_without_an_artifact_is_eager_and_says_how_to_build(tmp_path):
    reg = Registrar.load("default", backend="auto", compiled_dir=tmp_path)
    assert reg.backend == "eager" and reg.compiled is None
    assert "`regformer compile` builds one" in reg.backend_note
    # issue 34: for a detected LiDAR the hint builds that LiDAR's image, or says it cannot
    from regformer_ros.model.projection import SensorConfig
    from regformer_ros.protocol import SENSOR_PRESETS
    reg.adapt_to(SENSOR_PRESETS["hdl32e"])
    assert reg.backend == "eager" and "`regformer compile --sensor hdl32e`" in reg.backend_note
    reg.adapt_to(SensorConfig(height=50, width=1024, fov_up_deg=5.0, fov_down_deg=-40.0))
    assert "no preset" in reg.backend_note and "sensor:=NAME" in reg.backend_note


@needs_cxx
def test_other_weights_do_not_use_the_artifact(cache):
    import torch

    reg = Registrar.load("default", backend="eager")
    with torch.no_grad():
        next(reg.model.parameters()).add_(1e-3)    # other weights: another key
    assert reg.use_backend("auto", cache).startswith("network backend: eager")
    assert reg.backend == "eager"
    key_a = aot.artifact_dir(reg.model, reg.device, cache)[0]
    key_b = aot.artifact_dir(Registrar.load("default", backend="eager").model, reg.device, cache)[0]
    assert key_a != key_b and key_b.is_dir() and not key_a.exists()


@needs_cxx
def test_broken_artifact_falls_back_or_raises(cache, tmp_path):
    reg = Registrar.load("default", backend="eager")
    good, _ = aot.artifact_dir(reg.model, reg.device, cache)
    bad_root = tmp_path / "bad"
    bad = bad_root / "compiled" / good.name
    shutil.copytree(good, bad)
    data = (bad / aot.PAIR_FILE).read_bytes()
    (bad / aot.PAIR_FILE).write_bytes(data[: len(data) // 3])   # truncated package
    note = reg.use_backend("auto", bad_root)
    assert reg.backend == "eager" and "unusable" in note
    with pytest.raises(aot.CompiledError):
        reg.use_backend("aoti", bad_root)
    with pytest.raises(ValueError, match="backend must be one of"):
        reg.use_backend("onnx")


@needs_cxx
def test_verify_catches_a_network_that_disagrees(cache):
    """An artifact checked against a network with other weights (same key forced) fails."""
    import torch

    reg = Registrar.load("default", backend="eager")
    directory, _ = aot.artifact_dir(reg.model, reg.device, cache)
    net = aot.CompiledNetwork(directory, reg.device)
    assert net.verify(reg.model) < aot.VERIFY_TOLERANCE
    with torch.no_grad():
        reg.model.head.fc_t.bias.add_(0.5)             # the eager translation moves by 0.5 m
    with pytest.raises(aot.CompiledError, match="disagrees"):
        net.verify(reg.model)


def test_bench_prints_every_stage_and_the_odometry_loop(tmp_path, capsys):
    """regformer bench: network stages, the node's two lanes (the tracking lane per scan:
    decode ... map insert; the network lane per pair: projection ... refine) and peak RSS, as
    text and JSON; each lane's stages add up to about its whole."""
    import json

    from regformer_ros.cli.bench import LANE_STAGES, TRACKING_STAGES
    from regformer_ros.cli.main import main

    out = tmp_path / "bench.json"
    assert main(["bench", "--backend", "eager", "--points", "20000", "--runs", "1",
                 "--warmup", "0", "--scans", "3", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    for _, label in TRACKING_STAGES + LANE_STAGES:
        assert label in text
    fig = json.loads(out.read_text())
    odo = fig["odometry"]
    assert fig["backend"] == "eager" and fig["peak_rss_mb"] > 100
    assert fig["encoder_ms_per_scan"] > 0 and fig["bat_heads_ms_per_pair"] > 0
    assert odo["scans"] == 3 and odo["accepted"] == 3 and odo["pairs_published"] == 3
    for key, _ in TRACKING_STAGES + LANE_STAGES:
        assert odo[key] >= 0, key
    assert odo["track_ms"] > 0 and odo["track_preprocess_ms"] > 0
    assert odo["encoder_ms"] > 0 and odo["bat_heads_ms"] > 0 and odo["refine_ms"] > 0
    parts = sum(odo[k] for k, _ in TRACKING_STAGES)
    assert 0.7 * odo["track_scan_ms"] < parts <= 1.2 * odo["track_scan_ms"], (
        parts, odo["track_scan_ms"])
    parts = sum(odo[k] for k, _ in LANE_STAGES)
    assert 0.7 * odo["pair_ms"] < parts <= 1.2 * odo["pair_ms"], (parts, odo["pair_ms"])


def test_compile_cli_help():
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-m", "regformer_ros.cli.main", "compile", "--help"],
                         capture_output=True, text=True)
    assert out.returncode == 0 and "--cache-dir" in out.stdout and "--force" in out.stdout


def test_a_failed_build_is_one_clear_error_and_leaves_nothing(tmp_path, monkeypatch):
    """No C++ compiler (CXX points at a missing program): CompiledError, no artifact folder;
    backend auto still gives a working eager registrar."""
    import torch._inductor.config as inductor_config

    reg = Registrar.load("default", backend="eager")
    monkeypatch.setattr(inductor_config.cpp, "cxx", ("/nonexistent/c++",))
    with pytest.raises(aot.CompiledError, match="building the compiled network failed"):
        aot.build(reg.model, reg.device, tmp_path, progress=lambda text: None)
    directory, _ = aot.artifact_dir(reg.model, reg.device, tmp_path)
    assert not directory.exists()
    assert not [p for p in (tmp_path / "compiled").iterdir()]   # no half-written temp folder
    assert reg.use_backend("auto", tmp_path).startswith("network backend: eager")
