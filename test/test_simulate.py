"""Synthetic LiDAR simulator: determinism, KITTI layout round trip, geometry, motion, CLI."""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial import cKDTree

from regformer_ros.cli.main import main
from regformer_ros.data.kitti import KittiSequence, read_calib_tr
from regformer_ros.data.simulate import (BUILDING, BUSH, FENCE, GROUND, KERB, MOVING_CAR,
                                         SceneStyle, SimConfig,
                                         Simulator, beam_elevations, default_calibration,
                                         normalize_seq, simulate_sequence)
from regformer_ros.geometry import (euler_to_matrix, invert_transform, make_transform,
                                    matrix_to_yaw, rotation_angle_deg, transform_points_np)
from regformer_ros.protocol import LIDAR_RATE_HZ, SENSOR_PRESETS, sensor_preset

SMALL = sensor_preset("vlp16", width=360)             # where resolution does not matter
MEDIUM = sensor_preset("nuscenes", width=720)         # 32 beams, enough for surface checks


def _cfg(**kw) -> SimConfig:
    base = dict(seed=5, frames=6, sensor=SMALL)
    base.update(kw)
    return SimConfig(**base)


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """A 6-frame 32-beam sequence written to disk, with the simulator that wrote it."""
    root = tmp_path_factory.mktemp("sim")
    cfg = _cfg(sensor=MEDIUM)
    seq_dir = simulate_sequence(root, "2", cfg, progress=False)
    return root, seq_dir, Simulator(cfg)


# ------------------------------------------------------------------ determinism


def test_same_seed_same_data_any_order():
    a, b = Simulator(_cfg()), Simulator(_cfg())
    np.testing.assert_array_equal(a.poses_lidar, b.poses_lidar)
    s3 = b.scan(3)                                      # b draws scan 3 before scan 1
    b.scan(1)
    np.testing.assert_array_equal(a.scan(3), s3)
    np.testing.assert_array_equal(a.scan(3), b.scan(3))


def test_different_seeds_differ():
    a, b = Simulator(_cfg(seed=1, frames=50)), Simulator(_cfg(seed=2, frames=50))
    assert not np.allclose(a.poses_lidar[-1], b.poses_lidar[-1], atol=0.1)
    assert not np.allclose(a.speeds, b.speeds)
    pa, pb = a.scan(0), b.scan(0)
    assert pa.shape != pb.shape or not np.allclose(pa, pb)


def test_longer_sequence_starts_with_the_same_frames():
    short, long = Simulator(_cfg(frames=20)), Simulator(_cfg(frames=60))
    np.testing.assert_array_equal(short.poses_lidar, long.poses_lidar[:20])
    np.testing.assert_array_equal(short.scan(19), long.scan(19))


def test_config_validation():
    for bad in (dict(frames=0), dict(dropout=1.0), dict(noise_std=-1.0), dict(max_range=0.0),
                dict(speed_min=5.0, speed_max=2.0), dict(beam_profile=0.0)):
        with pytest.raises(ValueError):
            _cfg(**bad)
    with pytest.raises(ValueError):
        normalize_seq("abc")
    with pytest.raises(ValueError):
        normalize_seq("123")
    assert normalize_seq(7) == "07" and normalize_seq("00") == "00"
    with pytest.raises(IndexError):
        Simulator(_cfg()).scan(6)


# ------------------------------------------------------------------ KITTI layout


def test_layout_and_calibration(written):
    root, seq_dir, sim = written
    assert seq_dir == root / "sequences" / "02"
    bins = sorted((seq_dir / "velodyne").glob("*.bin"))
    assert [p.name for p in bins] == [f"{i:06d}.bin" for i in range(6)]
    assert not list((seq_dir / "velodyne").glob("*.tmp"))
    Tr = read_calib_tr(seq_dir / "calib.txt")
    np.testing.assert_allclose(Tr, default_calibration(), atol=1e-12)
    # KITTI axes: camera z = lidar x, camera x = -lidar y, camera y = -lidar z; a tiny rotation
    axes = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float)
    assert 0.05 < rotation_angle_deg(Tr[:3, :3] @ axes.T) < 2.0
    assert 0.01 < np.linalg.norm(Tr[:3, 3]) < 1.0
    np.testing.assert_allclose(Tr[:3, :3] @ Tr[:3, :3].T, np.eye(3), atol=1e-12)
    times = np.loadtxt(seq_dir / "times.txt")
    np.testing.assert_allclose(times, np.arange(6) / LIDAR_RATE_HZ, atol=1e-9)


def test_poses_round_trip_through_kitti_reader(written):
    root, _, sim = written
    seq = KittiSequence(root, "02")
    assert len(seq) == 6
    np.testing.assert_array_equal(seq.poses_cam[0], np.eye(4))
    np.testing.assert_allclose(sim.poses_lidar[0], np.eye(4), atol=0)
    # the camera-frame file is not the LiDAR trajectory: readers must apply Tr
    assert not np.allclose(seq.poses_cam[-1][:3, 3], sim.poses_lidar[-1][:3, 3], atol=0.05)
    np.testing.assert_allclose(seq.poses_lidar, sim.poses_lidar, rtol=0, atol=1e-9)
    for i in (0, 5):
        np.testing.assert_array_equal(seq.scan(i), sim.scan(i))
    np.testing.assert_allclose(seq.pair_gt(1, 4), sim.pair_gt(1, 4), atol=1e-9)


def test_written_static_scans_align_under_ground_truth(written):
    """Ground + building hits of scan j, moved by the file's T_ij, land on scan i's surfaces."""
    root, _, sim = written
    seq = KittiSequence(root, "02")
    i, j = 0, 4
    pi, li = sim.scan_with_labels(i)
    pj, lj = sim.scan_with_labels(j)
    np.testing.assert_array_equal(seq.scan(j), pj)
    keep_i, keep_j = np.isin(li, [GROUND, BUILDING]), np.isin(lj, [GROUND, BUILDING])
    ref = pi[keep_i, :3].astype(np.float64)
    tree = cKDTree(ref)

    def point_to_plane(T: np.ndarray) -> float:
        q = transform_points_np(T, pj[keep_j, :3].astype(np.float64))
        dist, idx = tree.query(q, k=16)
        nb = ref[idx]
        c = nb.mean(1)
        X = nb - c[:, None]
        _, v = np.linalg.eigh(np.einsum("nki,nkj->nij", X, X))
        d = np.abs(((q - c) * v[:, :, 0]).sum(1))        # distance to the local PCA plane
        return float(np.median(d[dist[:, 0] < 1.0]))

    T = seq.pair_gt(i, j)
    assert np.linalg.norm(T[:3, 3]) > 1.0                 # the frames really are apart
    perturbed = make_transform(euler_to_matrix(0, 0, math.radians(1.0)), [0.3, 0.3, 0.1]) @ T
    good, bad = point_to_plane(T), point_to_plane(perturbed)
    assert good < 0.03, good
    assert bad > 3 * good, (good, bad)

    # and exactly: in the world, the moved points lie on the simulator's own surfaces
    w = transform_points_np(sim.world_poses[i] @ T, pj[:, :3].astype(np.float64))
    dz = np.abs(w[lj == GROUND, 2] - sim.terrain.height(w[lj == GROUND, 0], w[lj == GROUND, 1]))
    db = sim.static_boxes.surface_distance(w[lj == BUILDING])
    assert np.median(dz) < 0.02 and np.percentile(dz, 99) < 0.1
    assert np.median(db) < 0.03 and np.percentile(db, 99) < 0.15


# ------------------------------------------------------------------ scan geometry


def test_full_resolution_point_count():
    sim = Simulator(SimConfig(seed=0, frames=1))
    assert sim.config.sensor == SENSOR_PRESETS["kitti"]
    assert sim.directions.shape == (64 * 1792, 3)
    pts = sim.scan(0)
    assert pts.dtype == np.float32 and pts.shape[1] == 4
    # 114,688 rays; ~7 % random drop-out plus sky / beyond-range misses
    assert 90_000 <= len(pts) <= 64 * 1792 * (1 - 0.05), len(pts)


@pytest.mark.parametrize("preset", ["vlp16", "nuscenes"])
def test_points_within_fov_and_range(preset):
    sensor = sensor_preset(preset, width=360)
    cfg = SimConfig(seed=3, frames=3, sensor=sensor, max_range=60.0)
    sim = Simulator(cfg)
    pts, labels = sim.scan_with_labels(2)
    assert len(pts) > 0.5 * sensor.height * sensor.width
    assert np.isfinite(pts).all()
    xyz = pts[:, :3].astype(np.float64)
    r = np.linalg.norm(xyz, axis=1)
    el = np.degrees(np.arcsin(xyz[:, 2] / r))
    assert el.max() <= sensor.fov_up_deg and el.min() >= sensor.fov_down_deg
    # every point lies on one of the beams
    beams = np.degrees(beam_elevations(sensor))
    assert np.abs(el[:, None] - beams[None]).min(1).max() < 1e-3
    assert r.max() <= cfg.max_range and r.min() > 2.0
    assert 0.0 <= pts[:, 3].min() and pts[:, 3].max() <= 1.0 and pts[:, 3].std() > 0.02
    assert set(np.unique(labels)) >= {GROUND, BUILDING}


def test_hdl64_beams_are_nonuniform_and_span_the_fov():
    el = np.degrees(beam_elevations(SENSOR_PRESETS["kitti"]))
    assert el.shape == (64,) and np.all(np.diff(el) < 0)
    assert abs(el[0] - 2.0) < 0.05 and abs(el[-1] + 24.8) < 0.05
    gaps = -np.diff(el)
    assert gaps[-1] > 1.5 * gaps[0]                        # denser near the top, like the HDL-64E
    u = np.degrees(beam_elevations(SENSOR_PRESETS["nuscenes"]))
    np.testing.assert_allclose(np.diff(u), np.diff(u)[0], atol=1e-9)


def test_dropout_and_noise():
    clean = Simulator(_cfg(dropout=0.0, noise_std=0.0)).scan(1)
    dropped = Simulator(_cfg(dropout=0.3, noise_std=0.0)).scan(1)
    assert abs(len(dropped) / len(clean) - 0.7) < 0.03
    noisy = Simulator(_cfg(dropout=0.0, noise_std=0.05)).scan(1)
    assert len(noisy) == len(clean)
    dr = np.linalg.norm(noisy[:, :3], axis=1) - np.linalg.norm(clean[:, :3], axis=1)
    assert abs(dr.std() - 0.05) < 0.005 and abs(dr.mean()) < 0.005


class _Brute(Simulator):
    """The simulator testing every ray against every object (no angular windows)."""

    def _windows(self, az_c, *args):
        z = np.zeros(len(az_c), np.int64)
        return z, np.full(len(az_c), self.W), z, np.full(len(az_c), self.H)


def _assert_culling_loses_nothing(cfg: SimConfig, frames) -> None:
    """Scans (points and labels) of ``frames`` equal with and without culling."""
    fast, brute = Simulator(cfg), _Brute(cfg)
    for index in brute._index:                             # and no range pre-filter either
        index.reach = 1e9
    for i in frames:
        a, la = fast.scan_with_labels(i)
        b, lb = brute.scan_with_labels(i)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(la, lb)


def test_culling_matches_brute_force():
    """The angular-window culling never loses a hit: same scan as testing every ray."""

    cfg = _cfg(sensor=sensor_preset("nuscenes", width=180), frames=40, terrain_amplitude=1.5)
    _assert_culling_loses_nothing(cfg, (0, 39))


# ------------------------------------------------------------------ motion


def test_motion_is_plausible():
    cfg = _cfg(seed=11, frames=1200)
    sim = Simulator(cfg)                                   # trajectory only: no scans
    P = sim.poses_lidar
    assert P.shape == (1200, 4, 4)
    np.testing.assert_array_equal(P[0], np.eye(4))
    step = np.linalg.norm(np.diff(P[:, :3, 3], axis=0), axis=1)
    speed = step * LIDAR_RATE_HZ
    assert speed.min() >= cfg.speed_min - 0.05 and speed.max() <= cfg.speed_max + 0.3
    assert 6.0 < np.median(speed) < 13.0
    assert speed.std() > 0.3                               # speed changes
    yaw = np.unwrap([matrix_to_yaw(T[:3, :3]) for T in P])
    assert np.ptp(yaw) > math.radians(20)                  # it turns
    rel = [invert_transform(P[k]) @ P[k + 1] for k in range(len(P) - 1)]
    assert max(rotation_angle_deg(T[:3, :3]) for T in rel) < 3.0   # smooth, 10 Hz
    ups = np.degrees(np.arccos(np.clip(np.einsum("ni,i->n", P[:, :3, 2], P[0, :3, 2]), -1, 1)))
    assert ups.max() < 8.0                                 # gentle pitch / roll
    # forward motion is along the sensor's x axis (a car, not a crab)
    fwd = np.array([T[:3, 3] / max(np.linalg.norm(T[:3, 3]), 1e-9) for T in rel])[step > 0.3]
    assert np.median(fwd[:, 0]) > 0.99


def test_speed_range_is_respected():
    cfg = _cfg(seed=4, frames=600, speed_min=3.0, speed_max=6.0)
    step = np.linalg.norm(np.diff(Simulator(cfg).poses_lidar[:, :3, 3], axis=0), axis=1)
    speed = step * LIDAR_RATE_HZ
    assert speed.min() >= 3.0 - 0.05 and speed.max() <= 6.0 + 0.1


def test_moving_cars_are_consistent_per_frame_time():
    cfg = _cfg(seed=2, frames=80, moving_cars_per_km=40.0)
    sim = Simulator(cfg)
    found = 0
    for i in range(0, 70, 3):
        pts, labels = sim.scan_with_labels(i)
        car = labels == MOVING_CAR
        if car.sum() < 15:
            continue
        w = transform_points_np(sim.world_poses[i], pts[car, :3].astype(np.float64))
        cars_now, cars_later = sim.moving_cars(i), sim.moving_cars(i + 10)
        d_now = cars_now.surface_distance(w, per_box=True)
        now = d_now.min(1)
        assert np.median(now) < 0.03 and np.percentile(now, 95) < 0.1
        # the same cars one second later: moved away from where they were seen
        ident = cars_now.ident[d_now.argmin(1)]
        row = {k: r for r, k in enumerate(cars_later.ident)}
        assert all(k in row for k in ident)
        d_later = cars_later.surface_distance(w, per_box=True)
        later = d_later[np.arange(len(w)), [row[k] for k in ident]]
        assert np.median(later) > 1.0
        found += 1
    assert found >= 2


# ------------------------------------------------------------------ CLI


def test_cli_help(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["simulate", "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    for opt in ("--frames", "--seed", "--seq", "--sensor", "--beams", "--fov-up", "--columns"):
        assert opt in out


def test_cli_bad_arguments(tmp_path, capsys):
    assert main(["simulate", str(tmp_path), "--frames", "0"]) == 2
    assert main(["simulate", str(tmp_path), "--seq", "x1"]) == 2
    assert main(["simulate", str(tmp_path), "--dropout", "1.5"]) == 2
    assert main(["simulate", str(tmp_path), "--fov-up", "-40", "--sensor", "nuscenes"]) == 2
    err = capsys.readouterr().err
    assert err.count("regformer: error:") == 4 and len(err.strip().splitlines()) == 4
    with pytest.raises(SystemExit) as exc:
        main(["simulate", str(tmp_path), "--frames", "many"])
    assert exc.value.code == 2
    with pytest.raises(SystemExit) as exc:
        main(["simulate", str(tmp_path), "--sensor", "hdl999"])
    assert exc.value.code == 2
    assert not (tmp_path / "sequences").exists()


def test_cli_writes_and_refuses_to_mix_sequences(tmp_path):
    args = ["simulate", str(tmp_path), "--seq", "7", "--sensor", "vlp16", "--columns", "90",
            "--seed", "3", "--quiet"]
    assert main(args + ["--frames", "4"]) == 0
    seq = KittiSequence(tmp_path, "07")
    assert len(seq) == 4 and seq.scan(0).shape[1] == 4
    assert main(args + ["--frames", "2"]) == 2             # would leave stale scans behind
    assert main(args + ["--frames", "2", "--overwrite"]) == 0
    seq = KittiSequence(tmp_path, "07")
    assert len(seq) == 2 and len(seq.poses_cam) == 2
    expect = Simulator(SimConfig(seed=3, frames=2, sensor=sensor_preset("vlp16", width=90)))
    np.testing.assert_array_equal(seq.scan(1), expect.scan(1))


def test_hdl64e_laser_table_two_blocks_and_cli(tmp_path):
    """beam_profile 'hdl64e': the HDL-64E S2's two laser blocks (1/3 deg then 1/2 deg), inside
    the KITTI FOV; a sensor with another beam count is refused."""
    from regformer_ros.cli.main import main
    from regformer_ros.protocol import HDL64E_ELEVATIONS_DEG

    kitti = sensor_preset("kitti")
    el = np.degrees(beam_elevations(kitti, "hdl64e"))
    assert el.shape == (64,) and (np.diff(el) < 0).all()
    np.testing.assert_allclose(np.diff(el[1:32]), -1.0 / 3.0, atol=1e-9)
    np.testing.assert_allclose(np.diff(el[32:]), -0.5, atol=1e-9)
    assert kitti.fov_down_deg < el[-1] and el[0] < kitti.fov_up_deg
    np.testing.assert_allclose(el[1:], HDL64E_ELEVATIONS_DEG[1:])
    with pytest.raises(ValueError, match="hdl64e"):
        beam_elevations(MEDIUM, "hdl64e")
    with pytest.raises(ValueError, match="beam_profile"):
        SimConfig(beam_profile="hdl32")
    sim = Simulator(SimConfig(seed=5151, frames=2, beam_profile="hdl64e"))
    pts = sim.scan(0)
    ang = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    assert ang.max() < 2.5 and ang.min() > -25.0 and len(pts) > 10000
    # the CLI: a KITTI-layout sequence with the table, and a clear error for a wrong value
    assert main(["simulate", str(tmp_path), "--seq", "0", "--frames", "1", "--seed", "5151",
                 "--beam-profile", "hdl64e", "--quiet"]) == 0
    assert (tmp_path / "sequences" / "00" / "velodyne" / "000000.bin").is_file()
    assert main(["simulate", str(tmp_path / "b"), "--beam-profile", "steep", "--quiet"]) != 0


def test_beam_dropout_silences_whole_lasers_and_leaves_the_default_unchanged():
    base = Simulator(SimConfig(seed=5151, frames=2, sensor=MEDIUM))
    same = Simulator(SimConfig(seed=5151, frames=2, sensor=MEDIUM, beam_dropout=0.0))
    np.testing.assert_array_equal(base.scan(1), same.scan(1))
    sim = Simulator(SimConfig(seed=5151, frames=2, sensor=MEDIUM, beam_dropout=0.5))
    el = sim.elevations

    def rows(pts):
        ang = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
        return set(np.abs(ang[:, None] - el[None, :]).argmin(1).tolist())

    full, some = rows(base.scan(1)), rows(sim.scan(1))
    assert len(full) >= 0.9 * len(el)
    assert some < full and 0.25 * len(el) < len(some) < 0.75 * len(el), (len(some), len(full))
    assert rows(sim.scan(0)) != some                   # other lasers drop in another scan
    with pytest.raises(ValueError, match="beam_dropout"):
        SimConfig(beam_dropout=1.0)


# ------------------------------------------------------------------ layouts, randomisation


@pytest.mark.parametrize("scene,expect", [("canyon", {KERB}), ("grid", {KERB}),
                                          ("suburb", {KERB, FENCE, BUSH}),
                                          ("open", {FENCE, BUSH})])
def test_layouts_have_their_clutter_and_are_deterministic(scene, expect):
    cfg = SimConfig(seed=5701, frames=3, sensor=MEDIUM, scene=scene)
    sim = Simulator(cfg)
    assert sim.style.layout == scene and sim.config == cfg      # no randomisation asked
    labels = set()
    for i in range(3):
        pts, lab = sim.scan_with_labels(i)
        labels |= set(np.unique(lab).tolist())
        assert np.isfinite(pts).all() and len(pts) > 1000
    assert expect <= labels, (scene, labels)
    again = Simulator(cfg)
    np.testing.assert_array_equal(again.scan(2), sim.scan(2))
    np.testing.assert_array_equal(again.poses_lidar, sim.poses_lidar)


def test_street_without_randomisation_is_the_original_simulator():
    sim = Simulator(SimConfig(seed=5701, frames=3, sensor=MEDIUM))
    assert sim.style == SceneStyle() and sim.config is sim.requested_config
    labels = set(np.unique(sim.scan_with_labels(1)[1]).tolist())
    assert not labels & {BUSH, FENCE, KERB}


def test_random_scene_and_randomize_draw_per_seed():
    layouts, noise = set(), set()
    for seed in range(5710, 5730):
        sim = Simulator(SimConfig(seed=seed, frames=2, scene="random", randomize=True))
        layouts.add(sim.style.layout)
        noise.add(round(sim.config.noise_std, 6))
        c = sim.config
        assert 0.01 <= c.noise_std <= 0.035 and 1.5 <= c.mount_height <= 2.1
        assert c.beam_profile == "hdl64e" or 0.5 <= c.beam_profile <= 0.8
        assert sim.requested_config.noise_std == SimConfig().noise_std
    assert len(layouts) >= 4 and len(noise) == 20


def test_mount_tilt_and_glass_keep_the_ground_truth_and_lose_returns():
    """A tilted mount turns the sensor (the ground is no longer level in its frame) while
    static surfaces still align under pair_gt; glass windows and weak returns drop points."""
    base = dict(seed=5702, frames=8, sensor=MEDIUM, scene="canyon", noise_std=0.0,
                terrain_amplitude=0.0)
    flat = Simulator(SimConfig(**base))
    tilted = Simulator(SimConfig(**base, mount_roll_deg=2.0, mount_pitch_deg=-1.5))
    R = np.linalg.inv(flat.world_poses[0][:3, :3]) @ tilted.world_poses[0][:3, :3]
    assert abs(rotation_angle_deg(R) - math.hypot(2.0, 1.5)) < 0.05

    def misfit(sim, T=None):
        """Median nearest-neighbour distance of scan 6's static points moved into scan 1."""
        pi, li = sim.scan_with_labels(1)
        pj, lj = sim.scan_with_labels(6)
        ki, kj = np.isin(li, [GROUND, BUILDING]), np.isin(lj, [GROUND, BUILDING])
        q = transform_points_np(sim.pair_gt(1, 6) if T is None else T,
                                pj[kj, :3].astype(np.float64))
        return float(np.median(cKDTree(pi[ki, :3]).query(q)[0]))

    # as good as the level mount's (the 32-beam scans' sampling sets the floor)
    assert misfit(tilted) < 1.3 * misfit(flat)

    def ground_tilt_deg(sim):
        pts, lab = sim.scan_with_labels(0)
        g = pts[(lab == GROUND) & (np.hypot(pts[:, 0], pts[:, 1]) < 15.0), :3]
        a, b, _ = np.linalg.lstsq(np.c_[g[:, :2], np.ones(len(g))], g[:, 2], rcond=None)[0]
        return math.degrees(math.atan(math.hypot(a, b)))

    assert ground_tilt_deg(flat) < 0.3 and abs(ground_tilt_deg(tilted) - 2.5) < 0.3
    # glass: facade hits of the canyon's buildings fall in a window grid without returns
    clear = Simulator(SimConfig(**base))
    clear._boxes.glass[:] = False
    n_glass = (flat.scan_with_labels(3)[1] == BUILDING).sum()
    n_clear = (clear.scan_with_labels(3)[1] == BUILDING).sum()
    assert flat._boxes.glass.any() and n_glass < 0.95 * n_clear, (n_glass, n_clear)
    weak = Simulator(SimConfig(**base, intensity_range_m=40.0, min_intensity=0.1))
    a, b = flat.scan(3), weak.scan(3)
    assert len(b) < 0.98 * len(a), (len(a), len(b))
    rng_a, rng_b = np.linalg.norm(a[:, :3], axis=1), np.linalg.norm(b[:, :3], axis=1)
    assert np.percentile(rng_b, 90) < np.percentile(rng_a, 90)   # far, weak returns go first


def test_culling_matches_brute_force_with_layout_clutter_and_tilt():
    """Kerbs, fences, porous foliage, glass and a tilted mount: culling still loses nothing."""

    cfg = SimConfig(seed=5703, frames=30, sensor=sensor_preset("nuscenes", width=180),
                    scene="suburb", terrain_amplitude=1.5, mount_roll_deg=2.5,
                    mount_pitch_deg=-2.0, min_intensity=0.03, intensity_range_m=60.0)
    _assert_culling_loses_nothing(cfg, (0, 29))


def test_cli_scene_and_randomize_record_their_settings(tmp_path):
    import json

    assert main(["simulate", str(tmp_path), "--seq", "4", "--frames", "2", "--seed", "5704",
                 "--scene", "random", "--randomize", "--beams", "16", "--columns", "256",
                 "--quiet"]) == 0
    rec = json.loads((tmp_path / "sequences" / "04" / "sim.json").read_text())
    assert rec["layout"] in ("street", "canyon", "grid", "suburb", "open")
    assert rec["config"]["randomize"] and rec["config"]["noise_std"] != rec["requested"]["noise_std"]
    assert len(KittiSequence(tmp_path, "04")) == 2
    with pytest.raises(SystemExit) as exc:
        main(["simulate", str(tmp_path / "b"), "--scene", "moon", "--quiet"])
    assert exc.value.code == 2


def test_part_of_a_drive_is_re_based_and_can_be_unlabelled(tmp_path):
    cfg = SimConfig(seed=5705, frames=8, sensor=SMALL)
    sim = Simulator(cfg)
    simulate_sequence(tmp_path, "0", cfg, progress=False, frames=range(3, 7), sim=sim)
    part = KittiSequence(tmp_path, "00")
    assert len(part) == 4 and part.times[0] == 0.0
    np.testing.assert_allclose(part.times, sim.times[3:7] - sim.times[3], atol=1e-6)
    np.testing.assert_allclose(part.pair_gt(0, 3), sim.pair_gt(3, 6), atol=1e-6)
    np.testing.assert_array_equal(part.scan(1), sim.scan(4))
    simulate_sequence(tmp_path, "0", cfg, progress=False, overwrite=True, frames=range(0, 4),
                      poses=False, sim=sim)
    assert not KittiSequence(tmp_path, "00").has_ground_truth
    with pytest.raises(ValueError, match="step-1 part"):
        simulate_sequence(tmp_path, "1", cfg, progress=False, frames=range(0, 9))
