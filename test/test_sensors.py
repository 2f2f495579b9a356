"""Sensor geometry: presets, detection from the data (real HDL-32E and HDL-64E scans in
../shared/data, fresh simulated VLP-16 / OS1-128 / Pandar128-like sensors), the network's
image for any sensor, and tilted mounts registered level."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from regformer_ros.data.kitti import KittiSequence
from regformer_ros.data.simulate import SimConfig, Simulator
from regformer_ros.geometry import euler_to_matrix, invert_transform, make_transform
from regformer_ros.protocol import (LIDAR_MODELS, SENSOR_PRESETS, mounted_fov, network_geometry,
                                    sensor_preset)
from regformer_ros.sensors import detect_sensor, match_preset, sensor_from_options

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"


def test_every_preset_is_a_valid_geometry_from_its_datasheet():
    for name, m in LIDAR_MODELS.items():
        g = SENSOR_PRESETS[name]
        assert (g.height, g.fov_up_deg, g.fov_down_deg) == (m.rows, m.fov_up_deg,
                                                            m.fov_down_deg), name
        assert g.width % 64 == 0 and abs(g.width - m.columns) < 64
    assert SENSOR_PRESETS["hdl64e"] == SENSOR_PRESETS["kitti"]
    assert match_preset(22.5, -22.5, 128) == "os1-128"
    assert match_preset(22.5, -22.5, 64) == "os1-64"
    assert match_preset(22.5, -22.5, 120) == "os1-128"      # 8 channels saw only sky
    assert match_preset(15.0, -25.0, 128) == "pandar128"
    assert match_preset(15.0, -25.0, 32) == "vlp32c"
    assert match_preset(30.0, -30.0, 64) == ""


@pytest.mark.parametrize("name, preset", [("hdl32e_frames0-7", "hdl32e"),
                                          ("kitti00_frames0-5", "hdl64e")])
def test_real_scans_are_recognised_with_no_parameters(name, preset):
    root = SHARED / name
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    seq = KittiSequence(root, "00")
    for i in (0, len(seq) - 1):
        pts = seq.scan(i)
        for cloud in (pts, pts[np.random.default_rng(i).permutation(len(pts))]):  # any order
            d = detect_sensor(cloud)
            assert d.preset == preset, d.describe()


def _scan_with_rings(sim, i):
    pts = sim.scan(i)
    el = np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1]))
    return pts, np.abs(el[:, None] - sim.elevations[None, :]).argmin(1)


@pytest.mark.parametrize("preset, seed, columns", [("vlp16", 8031, None),
                                                    ("os1-128", 8032, 512),
                                                    ("pandar128", 8033, 600)])
def test_simulated_sensors_are_detected_from_rings_organisation_scan_lines(preset, seed,
                                                                           columns):
    sensor = sensor_preset(preset, width=columns)
    sim = Simulator(SimConfig(seed=seed, frames=2, sensor=sensor, scene="suburb"))
    pts, rings = _scan_with_rings(sim, 1)
    assert detect_sensor(pts, rings).preset == preset             # a ring field
    d = detect_sensor(pts)                                        # scan-line order
    assert d.preset == preset and d.how == "scan-line order", d.describe()
    # an organised cloud (height = channels), empty returns as NaN
    img = np.full((sensor.height, sensor.width, 3), np.nan, np.float32)
    cols = ((np.arctan2(pts[:, 1], pts[:, 0]) + np.pi) / (2 * np.pi) * sensor.width).astype(int)
    img[rings, np.clip(cols, 0, sensor.width - 1)] = pts[:, :3]
    d = detect_sensor(img.reshape(-1, 3), organised_rows=sensor.height, columns=sensor.width)
    assert d.preset == preset and d.rows == sensor.height and d.how == "organised cloud"


def test_detection_refuses_what_is_not_a_lidar_scan():
    with pytest.raises(ValueError, match="too few"):
        detect_sensor(np.full((1000, 3), np.nan))
    with pytest.raises(ValueError, match="two distinct channels"):
        detect_sensor(np.c_[np.random.default_rng(0).normal(size=(2000, 2)) * 10,
                            np.zeros(2000)])


def test_sensor_options_and_the_network_image():
    assert sensor_from_options("auto") is None and sensor_from_options("weights") is None
    g = sensor_from_options("auto", rows=40, fov=(12.0, -18.0))
    assert (g.height, g.fov_up_deg, g.fov_down_deg) == (40, 12.0, -18.0)
    assert sensor_from_options("vlp16", fov=(14.0, -14.0)).fov_up_deg == 14.0
    with pytest.raises(ValueError, match="unknown sensor 'velo'"):
        sensor_from_options("velo")
    trained = SENSOR_PRESETS["kitti"]
    net = network_geometry(SENSOR_PRESETS["hdl32e"], trained)
    assert (net.height, net.width) == (64, 1792)          # the trained image size ...
    assert (net.fov_up_deg, net.fov_down_deg) == (10.67, -30.67)   # ... over the LiDAR's FOV
    # a 10 deg pitch widens a +-15 deg FOV by 10 deg at each end; inverted swaps the ends
    pitch = euler_to_matrix(0.0, np.radians(10), 0.0)
    up, down = mounted_fov(SENSOR_PRESETS["vlp32c"], pitch)
    assert up == pytest.approx(25.0, abs=1e-6) and down == pytest.approx(-35.0, abs=1e-6)
    up, down = mounted_fov(SENSOR_PRESETS["vlp32c"], euler_to_matrix(np.pi, 0.0, 0.0))
    assert up == pytest.approx(25.0, abs=1e-6) and down == pytest.approx(-15.0, abs=1e-6)


def test_a_sideways_tilted_mount_registers_exactly_as_the_level_scans():
    """A LiDAR mounted rolled 90 deg and pitched 10 deg (its scans are the level ones seen in
    that frame) with the mount as the extrinsic: the scans are levelled first, so the base
    motion is what the level scans give (geometry-only pipeline), and both match the truth."""
    from regformer_ros.odometry.odometry import Odometry
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.refine import RefineConfig

    sim = Simulator(SimConfig(seed=8041, frames=5, sensor=sensor_preset("nuscenes", width=720)))
    M = euler_to_matrix(np.pi / 2, np.radians(10), 0.0)       # LiDAR -> base rotation
    E = make_transform(M, [0.4, 0.0, 1.5])
    E_t = make_transform(np.eye(3), E[:3, 3])
    cfg = RefineConfig(threads=1)

    def run(extrinsic, rotate, level=True):
        pipe = RegistrationPipeline(None, seeds=("prior", "identity"), refine_config=cfg,
                                    odometry="pairs")
        odo = Odometry(pipe, extrinsic=extrinsic, level=level)
        out = []
        for i in range(len(sim)):
            pts = sim.scan(i)[:, :3]
            step = odo.process(pts @ M if rotate else pts, i * 100_000_000, "lidar")
            out.append(step)
        return out

    level = run(E_t, rotate=False)          # the level LiDAR at the same place
    tilted = run(E, rotate=True)            # the tilted one, levelled by its extrinsic
    gt = E_t @ sim.poses_lidar @ invert_transform(E_t)
    for a, b in zip(level[1:], tilted[1:]):
        assert a.accepted and b.accepted
        np.testing.assert_allclose(b.relative, a.relative, atol=2e-3)
    for k, b in enumerate(tilted[1:], 1):
        truth = invert_transform(gt[k - 1]) @ gt[k]
        assert np.linalg.norm(b.relative[:3, 3] - truth[:3, 3]) < 0.03
    # (GICP itself is frame-independent: this sideways mount also registers as given. What
    # levelling changes is the network's view and the z-up checks: docs/sensors/probes/tilted_mount.py)


def test_a_simulated_10_deg_pitched_sensor_registers_as_well_as_a_level_one():
    """The simulator's own tilted mount (its beams tilted on the vehicle), the mount as the
    extrinsic: every gap-1 base motion within 3 cm of the truth, as for the level sensor
    driving the same street (geometry-only pipeline; the network's side is in
    docs/sensors/probes/tilted_mount.py)."""
    from regformer_ros.odometry.odometry import Odometry
    from regformer_ros.registration.pipeline import RegistrationPipeline
    from regformer_ros.registration.refine import RefineConfig

    errors = {}
    for pitch in (0.0, 10.0):
        sim = Simulator(SimConfig(seed=8042, frames=5, sensor=sensor_preset("nuscenes", width=720),
                                  mount_pitch_deg=pitch))
        E = make_transform(euler_to_matrix(0.0, np.radians(pitch), 0.0), [0.0, 0.0, 1.7])
        pipe = RegistrationPipeline(None, seeds=("prior", "identity"),
                                    refine_config=RefineConfig(threads=1), odometry="pairs")
        odo = Odometry(pipe, extrinsic=E)
        gt = E @ sim.poses_lidar @ invert_transform(E)
        errs = []
        for i in range(len(sim)):
            step = odo.process(sim.scan(i)[:, :3], i * 100_000_000, "lidar")
            if i:
                assert step.accepted, (pitch, i, step.reason)
                truth = invert_transform(gt[i - 1]) @ gt[i]
                errs.append(np.linalg.norm(step.relative[:3, 3] - truth[:3, 3]))
        errors[pitch] = max(errs)
    assert errors[10.0] < 0.03 and errors[0.0] < 0.03, errors


def test_the_channel_spacing_is_measured_from_one_scan():
    """The elevation step between channels, from the elevation histogram of one scan: a
    simulated VLP-16 (2 deg) and HDL-32E (1.33 deg), the real HDL-64E (about 0.35 deg); a
    tilted mount measured in the LiDAR's
    frame (refine.preprocess takes the rotation that levelled the scan); points without
    channels never read as a sparse sensor."""
    import math

    from regformer_ros.registration.refine import GeometricRefiner
    from regformer_ros.sensors import channel_spacing_deg

    for preset, want in (("vlp16", 2.0), ("hdl32e", 41.34 / 31)):
        sim = Simulator(SimConfig(seed=8532, frames=3, sensor=sensor_preset(preset)))
        assert channel_spacing_deg(sim.scan(1)) == pytest.approx(want, abs=0.06), preset
    real = SHARED / "kitti00_frames0-5"
    if real.is_dir():
        assert 0.25 < channel_spacing_deg(KittiSequence(real, "00").scan(0)) < 0.45
    rng = np.random.default_rng(0)
    # no channels: noise peaks lie close together, so nothing is widened (or NaN)
    assert not channel_spacing_deg(rng.uniform(-50, 50, (30000, 3))) > 0.5
    assert math.isnan(channel_spacing_deg(np.zeros((0, 3))))
    # a VLP-16 pitched 10 deg on its mount, levelled before registration
    sim = Simulator(SimConfig(seed=8532, frames=3, sensor=sensor_preset("vlp16")))
    R = euler_to_matrix(0.0, math.radians(10.0), 0.0)
    level = (sim.scan(1)[:, :3] @ R.T).astype(np.float32)
    refiner = GeometricRefiner()
    told = math.degrees(refiner.preprocess(level, R).channel_spacing)
    assert told == pytest.approx(2.0, abs=0.06)
    # levelled points alone smear every channel over +-10 deg of elevation
    assert math.degrees(refiner.preprocess(level).channel_spacing) < 1.0


def test_node_rate_sends_a_drivers_ring_field_and_the_node_detects_the_real_sensor():
    """benchmarks/node_rate.py's ring field is each point's laser, as a driver writes it: the
    node's detection then finds the real HDL-64E (and its compiled network). The field it
    made up before (the elevation in 0.42 deg bins) made it detect a custom sensor."""
    from regformer_ros.sensors import laser_elevations_deg, velodyne_points

    root = SHARED / "kitti00_frames0-5"
    if not (root / "sequences" / "00").is_dir():
        pytest.skip("the shared real KITTI frames are not here")
    scan = KittiSequence(root, "00").scan(0)
    pts = velodyne_points(scan, laser_elevations_deg(scan))
    found = detect_sensor(pts[:, :3], rings=pts[:, 4])
    assert found.how == "ring field" and found.preset == "hdl64e", found
    assert pts[:, 4].min() >= 0 and pts[:, 4].max() <= 63
    binned = velodyne_points(scan, np.arange(-25.0, 30.0, 0.42))
    assert detect_sensor(binned[:, :3], rings=binned[:, 4]).preset == ""


def test_a_cropped_cloud_is_outvoted_by_the_clouds_around_it():
    """Issue 34: detection looks at several clouds. A VLP-16 cloud with its top eight
    channels cropped away (a self-filter, a roof) alone is not the VLP-16; voted with two
    whole clouds it is, and the note names what the odd one gave."""
    from regformer_ros.sensors import vote_detections

    sim = Simulator(SimConfig(seed=8022, frames=3, sensor=SENSOR_PRESETS["vlp16"]))
    whole = [detect_sensor(sim.scan(i)[:, :3]) for i in (0, 2)]
    pts = sim.scan(1)[:, :3]
    el = np.degrees(np.arctan2(pts[:, 2], np.linalg.norm(pts[:, :2], axis=1)))
    cropped = detect_sensor(pts[el < -1.0])
    assert [d.preset for d in whole] == ["vlp16", "vlp16"] and cropped.preset == ""
    found, note = vote_detections([cropped] + whole)
    assert found.preset == "vlp16" and note.startswith("2 of 3 clouds agree")
    assert cropped.describe().split(":")[0] in note
    assert vote_detections(whole) == (whole[0], "")
    found, _ = vote_detections([cropped, whole[0]])          # a tie: the preset wins
    assert found.preset == "vlp16"
    with pytest.raises(ValueError):
        vote_detections([])


def test_a_stream_is_detected_over_its_first_clouds_and_a_bag_as_the_node_would():
    """Issue 34: every tool detects over the first clouds (``sensors.detect_over``), and
    ``regformer compile --sensor auto --bag`` finds what the node would in that bag."""
    from regformer_ros.cli.compile import bag_sensor
    from regformer_ros.cli.main import CliError, main
    from regformer_ros.data.bag import write_kitti_bag
    from regformer_ros.sensors import DETECT_VOTES, detect_over

    sim = Simulator(SimConfig(seed=8023, frames=4, sensor=SENSOR_PRESETS["vlp16"]))
    pts = sim.scan(0)[:, :3]
    el = np.degrees(np.arctan2(pts[:, 2], np.linalg.norm(pts[:, :2], axis=1)))
    stream = [pts[el < -1.0]] + [sim.scan(i)[:, :3] for i in (1, 2, 3)]
    found, note, n = detect_over(stream)
    assert (found.preset, n) == ("vlp16", DETECT_VOTES) and note.startswith("2 of 3")
    found, note, n = detect_over([np.zeros((5, 3))] * 2 + stream[1:])   # unusable ones skipped
    assert (found.preset, note, n) == ("vlp16", "", 3)
    with pytest.raises(ValueError, match="no cloud told"):
        detect_over([np.zeros((5, 3))] * 9)

    root = SHARED / "hdl32e_frames0-7"
    if not root.is_dir():
        pytest.skip(f"{root} not present")
    import tempfile
    with tempfile.TemporaryDirectory() as tmp:
        bag = Path(tmp) / "hdl32e_bag"
        write_kitti_bag(KittiSequence(root, "00"), bag)
        geometry = bag_sensor(bag, "/points")
        assert geometry == SENSOR_PRESETS["hdl32e"]
        with pytest.raises(CliError, match="no topic|not in|missing"):
            bag_sensor(bag, "/nope")
    assert main(["compile", "--sensor", "auto"]) != 0          # auto needs --bag: one line
