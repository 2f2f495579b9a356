"""The simulator's output is bit-identical to what it was before ``data/simulate.py`` was split
into sim_scene / sim_sensor / sim_drive / sim_random (issue 24), and since the tree with the leaf
sim_config and the shorter scene and scan functions (issue 37).

``test/data/sim_hashes.json`` holds sha256 digests recorded with the single-file simulator:
for each case (every scene kind, randomisation on and off, several sensor presets and beam
tables, beam dropout, mount tilt, intensity falloff, weak returns, traffic or none, stops, other
scan rates) the drive (world poses, KITTI poses, times, speeds, tilt and yaw), the beams, the
calibration, the config used, the layout, the static scene tables, the traffic at frame 1, the
scans at frames 0 and 2 (points as float32 bytes and labels), scan_with_times at frame 1 (rolling
shutter on and off, start and end stamps), sweep twists and a pair's ground truth; long drives
(poses only); a written KITTI sequence (a part of a drive); beam_elevations, synthetic_scan and
default_calibration. The test recomputes them all and compares.

Float output is only bit-stable on one numpy build and one OpenBLAS kernel: the hashes are
recomputed in a child process with ``OPENBLAS_CORETYPE`` set to the kernel they were recorded
with (``openblas_coretype``: SkylakeX; on the AMD EPYC of 2026-12-21 OpenBLAS's own choice,
Zen, changed 64 of 464 hashes, and SkylakeX matched all), and the test skips (saying so) where
numpy's version differs from the recording's or the CPU cannot run that kernel (no AVX-512);
re-record with ``python test/test_simulate_split.py`` (only with a simulator known to be
unchanged).
"""
from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys
from dataclasses import asdict, fields
from pathlib import Path

import numpy as np
import pytest

HASHES = Path(__file__).resolve().parent / "data" / "sim_hashes.json"


def _h(*arrays) -> str:
    """sha256 over dtype, shape and bytes of each array (or the UTF-8 of a str)."""
    m = hashlib.sha256()
    for a in arrays:
        if isinstance(a, str):
            m.update(b"s" + a.encode())
            continue
        a = np.ascontiguousarray(a)
        m.update(f"{a.dtype.str}{a.shape}".encode())
        m.update(a.tobytes())
    return m.hexdigest()


def _table(obj) -> str:
    """Hash of a dataclass of arrays (None fields hashed as such)."""
    parts = []
    for f in fields(obj):
        v = getattr(obj, f.name)
        parts += [f.name, "None"] if v is None else [f.name, np.asarray(v)]
    return _h(*parts)


def _cases():
    from regformer_ros.protocol import sensor_preset as sp

    # (name, SimConfig kwargs, full: also scan_with_times variants / sweep twists)
    return [
        ("street_default_kitti", dict(seed=0, frames=3), True),
        ("street_hdl64e_beamdrop", dict(seed=1, frames=3, sensor=sp("kitti", width=600),
                                        beam_profile="hdl64e", beam_dropout=0.15), False),
        ("canyon_vlp16", dict(seed=2, frames=3, scene="canyon", sensor=sp("vlp16", width=720)),
         True),
        ("grid_hdl32e", dict(seed=3, frames=3, scene="grid", sensor=sp("hdl32e", width=704)),
         False),
        ("suburb_os1_64", dict(seed=4, frames=3, scene="suburb", sensor=sp("os1-64", width=512)),
         False),
        ("open_pandar64", dict(seed=5, frames=3, scene="open", sensor=sp("pandar64", width=600)),
         False),
        ("random_nuscenes", dict(seed=6, frames=3, scene="random",
                                 sensor=sp("nuscenes", width=600)), False),
        ("random_rand_kitti", dict(seed=7, frames=3, scene="random", randomize=True,
                                   sensor=sp("kitti", width=600)), True),
        ("street_rand_vlp16", dict(seed=8, frames=3, randomize=True,
                                   sensor=sp("vlp16", width=720)), False),
        ("canyon_rand_os1_64", dict(seed=9, frames=3, scene="canyon", randomize=True,
                                    sensor=sp("os1-64", width=512)), False),
        ("open_rand_pandar64", dict(seed=10, frames=3, scene="open", randomize=True,
                                    sensor=sp("pandar64", width=600)), False),
        ("grid_rand_hdl32e", dict(seed=11, frames=3, scene="grid", randomize=True,
                                  sensor=sp("hdl32e", width=704)), False),
        ("suburb_rand_kitti_p07", dict(seed=12, frames=3, scene="suburb", randomize=True,
                                       beam_profile=0.7, sensor=sp("kitti", width=600)), False),
        ("random_rand_s13", dict(seed=13, frames=3, scene="random", randomize=True,
                                 sensor=sp("vlp32c", width=600)), False),
        ("random_rand_kitti_hdl64e", dict(seed=43, frames=3, scene="random", randomize=True,
                                          sensor=sp("kitti", width=600)), False),
        ("random_rand_street", dict(seed=45, frames=3, scene="random", randomize=True,
                                    sensor=sp("hdl64e", width=600)), False),
        ("street_tilt_intensity", dict(seed=14, frames=3, sensor=sp("vlp16", width=720),
                                       mount_roll_deg=3.0, mount_pitch_deg=-2.0,
                                       intensity_range_m=60.0, min_intensity=0.05,
                                       noise_std=0.0, dropout=0.0, rate_hz=20.0,
                                       moving_cars_per_km=60.0, terrain_amplitude=1.5,
                                       max_range=70.0), True),
        ("street_flat_stops", dict(seed=15, frames=3, sensor=sp("os0-64", width=512),
                                   terrain_amplitude=0.0, moving_cars_per_km=0.0,
                                   stop_prob=1.0, speed_min=1.0, speed_typical=4.0,
                                   beam_profile=1.0, mount_height=2.2), False),
    ]


def _long_drives():
    from regformer_ros.protocol import sensor_preset as sp

    tiny = sp("vlp16", width=64)
    return [("long_street", dict(seed=0, frames=300, sensor=tiny)),
            ("long_rand_open", dict(seed=21, frames=200, scene="open", randomize=True,
                                    sensor=tiny)),
            ("long_grid_stops", dict(seed=22, frames=200, scene="grid", stop_prob=0.5,
                                     max_decel=5.0, rate_hz=5.0, sensor=tiny))]


def _drive_hashes(sim) -> dict:
    return {"world_poses": _h(sim.world_poses), "poses_lidar": _h(sim.poses_lidar),
            "times": _h(sim.times), "speeds": _h(sim.speeds),
            "tilt_yaw": _h(sim._tilt, sim._yaw)}


def compute_hashes(tmp_dir: Path) -> dict:
    from regformer_ros.data.simulate import (SimConfig, Simulator, beam_elevations,
                                             default_calibration, simulate_sequence,
                                             synthetic_scan)
    from regformer_ros.protocol import SENSOR_PRESETS, sensor_preset

    out = {}
    for name, kw, full in _cases():
        sim = Simulator(SimConfig(**kw))
        h = _drive_hashes(sim)
        h["config"] = _h(json.dumps(asdict(sim.config), sort_keys=True),
                         json.dumps(asdict(sim.requested_config), sort_keys=True))
        h["style"] = _h(repr(sim.style))
        h["beams"] = _h(sim.elevations, sim.azimuths, sim.directions)
        h["Tr"] = _h(sim.Tr)
        h["terrain"] = _h(sim.terrain.A, sim.terrain.kx, sim.terrain.ky, sim.terrain.phi)
        h["road"] = _h(sim.road.s, sim.road.kappa, sim.road.theta, sim.road.x, sim.road.y)
        h["boxes"] = _table(sim.static_boxes)
        h["cylinders"] = _table(sim._cyl)
        h["ellipsoids"] = _table(sim._ell)
        h["traffic"] = _table(sim._traffic)
        h["moving_cars_1"] = _table(sim.moving_cars(1))
        for i in (0, 2):
            pts, lab = sim.scan_with_labels(i)
            assert pts.dtype == np.float32
            h[f"scan_{i}"] = _h(pts)
            h[f"labels_{i}"] = _h(lab)
        pts, t = sim.scan_with_times(1)
        h["times_scan_1"] = _h(pts, t)
        h["pair_gt_0_2"] = _h(sim.pair_gt(0, 2))
        if full:
            for rs in (True, False):
                for stamp in ("start", "end"):
                    pts, t = sim.scan_with_times(1, rolling_shutter=rs, stamp=stamp)
                    h[f"times_scan_1_{rs}_{stamp}"] = _h(pts, t)
            h["twists"] = _h(*[sim.sweep_twist(i, s) for i in range(3) for s in ("start", "end")])
        out[name] = h
    for name, kw in _long_drives():
        out[name] = _drive_hashes(Simulator(SimConfig(**kw)))

    # a written part of a drive (times and poses re-based at its first frame)
    cfg = SimConfig(seed=31, frames=3, scene="suburb", randomize=True,
                    sensor=sensor_preset("vlp16", width=360))
    seq_dir = simulate_sequence(tmp_dir, "3", cfg, progress=False, frames=range(1, 3))
    root = seq_dir.parent.parent
    files = sorted(p for p in root.rglob("*") if p.is_file())
    out["written"] = {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                      for p in files}

    misc = {}
    for name in ("kitti", "vlp16", "hdl32e", "os1-64", "pandar64", "os0-128"):
        for prof in (None, 1.0, 0.6, 0.5):
            misc[f"beams_{name}_{prof}"] = _h(beam_elevations(SENSOR_PRESETS[name], prof))
    misc["beams_kitti_hdl64e"] = _h(beam_elevations(SENSOR_PRESETS["kitti"], "hdl64e"))
    misc["synthetic_scan"] = _h(synthetic_scan(5000, SENSOR_PRESETS["kitti"], 3),
                                synthetic_scan(3000, SENSOR_PRESETS["vlp16"], 4))
    misc["calibration"] = _h(default_calibration())
    out["misc"] = misc
    return out


def _avx512() -> bool:
    try:
        return " avx512f " in f" {Path('/proc/cpuinfo').read_text()} ".replace("\n", " ")
    except OSError:
        return False


def test_simulator_output_is_bit_identical_to_the_recording(tmp_path):
    rec = json.loads(HASHES.read_text())
    if rec["numpy"] != np.__version__:
        pytest.skip(f"hashes recorded with numpy {rec['numpy']}, this is {np.__version__}")
    core = rec.get("openblas_coretype", "SkylakeX")
    if core == "SkylakeX" and not _avx512():
        pytest.skip("hashes recorded with OpenBLAS's SkylakeX kernel; this CPU has no AVX-512")
    env = dict(os.environ, OPENBLAS_CORETYPE=core)
    out = tmp_path / "now.json"
    subprocess.run([sys.executable, __file__, "--compute", str(out), str(tmp_path / "w")],
                   env=env, check=True, timeout=600)
    now = json.loads(out.read_text())
    want = rec["hashes"]
    assert sorted(now) == sorted(want)
    diff = [f"{case}/{k}" for case in want for k in sorted(set(want[case]) | set(now[case]))
            if want[case].get(k) != now[case].get(k)]
    assert not diff, f"{len(diff)} hashes differ: {diff[:20]}"


if __name__ == "__main__":
    import tempfile

    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))
    if sys.argv[1:2] == ["--compute"]:      # the test's child: OPENBLAS_CORETYPE is set
        Path(sys.argv[3]).mkdir(parents=True, exist_ok=True)
        Path(sys.argv[2]).write_text(json.dumps(compute_hashes(Path(sys.argv[3]))))
        sys.exit(0)
    # re-record (only with a simulator known to be unchanged), with OpenBLAS's kernel named
    core = os.environ.get("OPENBLAS_CORETYPE", "SkylakeX")
    if os.environ.get("OPENBLAS_CORETYPE") != core:
        sys.exit(subprocess.call([sys.executable, __file__],
                                 env=dict(os.environ, OPENBLAS_CORETYPE=core)))
    with tempfile.TemporaryDirectory() as d:
        hashes = compute_hashes(Path(d))
    HASHES.parent.mkdir(exist_ok=True)
    HASHES.write_text(json.dumps({"numpy": np.__version__, "openblas_coretype": core,
                                  "hashes": hashes}, indent=1, sort_keys=True) + "\n")
    print(f"wrote {sum(len(v) for v in hashes.values())} hashes to {HASHES}")
