"""The one home for every constant of the protocol.

Sensor presets (projection geometry), evaluation thresholds, dataset splits and
pair gaps are defined here and read by training, evaluation, the node and the
tests alike. Nothing else in the package may hard-code these numbers.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Dict, Tuple


@dataclass(frozen=True)
class SensorConfig:
    """Cylindrical projection geometry of a spinning LiDAR.

    Attributes:
        height: rows H of the range image (one per beam).
        width: columns W of the range image (360 deg of azimuth).
        fov_up_deg: elevation of row 0 (top), degrees.
        fov_down_deg: elevation of row H - 1 (bottom), degrees.
        max_range: points farther than this horizontally (sqrt(x^2 + y^2)), metres, are dropped.
        min_range: points closer than this (3D norm), metres, are dropped (ego vehicle returns).
        clamp_fov: if True, out-of-FOV points are clamped to the border rows
            (the authors' release); if False (default) they are dropped.
    """

    height: int = 64
    width: int = 1792
    fov_up_deg: float = 2.0
    fov_down_deg: float = -24.8
    max_range: float = 50.0
    min_range: float = 0.5
    clamp_fov: bool = False

    def __post_init__(self) -> None:
        if self.height < 2 or self.width < 8:
            raise ValueError(f"sensor image too small: {self.height} x {self.width}")
        if not self.fov_up_deg > self.fov_down_deg:
            raise ValueError(
                f"fov_up_deg ({self.fov_up_deg}) must be above fov_down_deg ({self.fov_down_deg})")
        if self.max_range <= 0:
            raise ValueError("max_range must be positive")


#: The network's coarsest stride along the columns: an image width is a multiple of it.
COLUMN_STRIDE = 64


def image_width(columns: int) -> int:
    """A sensor's columns per turn -> the network image width: rounded down to a multiple of
    ``COLUMN_STRIDE``, at least one stride."""
    return max(COLUMN_STRIDE, int(columns) // COLUMN_STRIDE * COLUMN_STRIDE)


@dataclass(frozen=True)
class LidarModel:
    """A spinning LiDAR as its datasheet gives it (what detection matches against).

    Attributes:
        label: the maker's name for it.
        rows: channels (lasers).
        fov_up_deg, fov_down_deg: elevation of the top and bottom channel, degrees.
        columns: firings per revolution at 10 Hz.
    """

    label: str
    rows: int
    fov_up_deg: float
    fov_down_deg: float
    columns: int

    def geometry(self, **overrides) -> SensorConfig:
        """The sensor's own projection geometry: one row per channel, its FOV, its columns
        (rounded down to a multiple of 64, the network's coarsest stride)."""
        kw = dict(height=self.rows, width=image_width(self.columns),
                  fov_up_deg=self.fov_up_deg, fov_down_deg=self.fov_down_deg)
        kw.update({k: v for k, v in overrides.items() if v is not None})
        return SensorConfig(**kw)


#: The common spinning LiDARs, from their datasheets (vertical FOV as the top and bottom
#: channel's elevation; columns at 10 Hz). Ouster: the 1024 x 10 mode (512 and 2048 exist).
LIDAR_MODELS: Dict[str, LidarModel] = {
    "vlp16": LidarModel("Velodyne VLP-16 (Puck)", 16, 15.0, -15.0, 1800),
    "vlp32c": LidarModel("Velodyne VLP-32C (Ultra Puck)", 32, 15.0, -25.0, 1800),
    "hdl32e": LidarModel("Velodyne HDL-32E", 32, 10.67, -30.67, 2170),
    "hdl64e": LidarModel("Velodyne HDL-64E S2 (KITTI)", 64, 2.0, -24.8, 1792),
    "os0-64": LidarModel("Ouster OS0-64", 64, 45.0, -45.0, 1024),
    "os0-128": LidarModel("Ouster OS0-128", 128, 45.0, -45.0, 1024),
    "os1-64": LidarModel("Ouster OS1-64", 64, 22.5, -22.5, 1024),
    "os1-128": LidarModel("Ouster OS1-128", 128, 22.5, -22.5, 1024),
    "os2-64": LidarModel("Ouster OS2-64", 64, 11.25, -11.25, 1024),
    "os2-128": LidarModel("Ouster OS2-128", 128, 11.25, -11.25, 1024),
    "pandar64": LidarModel("Hesai Pandar64", 64, 15.0, -25.0, 1800),
    "pandar128": LidarModel("Hesai Pandar128E3X", 128, 15.0, -25.0, 1800),
    "pandarxt32": LidarModel("Hesai PandarXT-32", 32, 15.0, -16.0, 2000),
}

#: Sensor presets by name: every LIDAR_MODELS entry's own geometry, plus the names the paper
#: and the first releases used (kitti = HDL-64E in KITTI, nuscenes = nuScenes' 32 beams,
#: ouster64 = an OS1-64-like 33.2 deg sensor).
SENSOR_PRESETS: Dict[str, SensorConfig] = {
    "kitti": SensorConfig(height=64, width=1792, fov_up_deg=2.0, fov_down_deg=-24.8),
    "nuscenes": SensorConfig(height=32, width=1792, fov_up_deg=10.0, fov_down_deg=-30.0),
    "vlp16": SensorConfig(height=16, width=1792, fov_up_deg=15.0, fov_down_deg=-15.0),
    "ouster64": SensorConfig(height=64, width=1024, fov_up_deg=16.6, fov_down_deg=-16.6),
}
SENSOR_PRESETS.update({name: m.geometry() for name, m in LIDAR_MODELS.items()
                       if name not in SENSOR_PRESETS})


def mounted_fov(lidar: SensorConfig, rotation=None) -> Tuple[float, float]:
    """(top, bottom) elevation, degrees, that the LiDAR's top and bottom channel reach in the
    level frame when it is mounted with ``rotation`` (3, 3, LiDAR -> level; None = level).
    A 10 deg pitch widens a +-15 deg FOV to about +-25; an inverted mount swaps its ends."""
    import math

    if rotation is None:
        return lidar.fov_up_deg, lidar.fov_down_deg
    az = [2 * math.pi * k / 360 for k in range(360)]
    els = []
    for e in (math.radians(lidar.fov_up_deg), math.radians(lidar.fov_down_deg)):
        for a in az:
            d = (math.cos(e) * math.cos(a), math.cos(e) * math.sin(a), math.sin(e))
            z = sum(rotation[2][k] * d[k] for k in range(3))
            els.append(math.degrees(math.asin(max(-1.0, min(1.0, z)))))
    return max(els), min(els)


def network_geometry(lidar: SensorConfig, trained: SensorConfig, rotation=None
                     ) -> SensorConfig:
    """The image the network sees for a LiDAR: the size its weights were trained at (rows,
    columns: the attention windows and their position tables depend on it), spanning the
    LiDAR's own vertical FOV, so that no channel is cut off. Range limits stay the trained
    ones. A 16- or 32-channel sensor fills every 4th or 2nd row; a 128-channel one keeps the
    nearest return of each pair of channels.

    Chosen by measurement (docs/sensors/README.md, "Sensors"; docs/sensors/probes/network_image.py): on
    the real HDL-32E drive the network alone registered 28.3 % of the gap-5 pairs this way,
    20.7 % in the trained 64 x 1792 FOV (which cuts its channels above +2 and below -24.8 deg),
    78.2 % against 30.9 % on a fresh simulated VLP-16; a sensor's own 16 or 32 rows do not fit the
    trained windows at all.

    ``rotation`` (3, 3): the LiDAR's mount (LiDAR -> level frame); scans are registered level,
    so the image spans the elevations its channels reach there (:func:`mounted_fov`)."""
    up, down = mounted_fov(lidar, rotation)
    return replace(trained, fov_up_deg=round(up, 3), fov_down_deg=round(down, 3))


#: Nominal laser elevations of the Velodyne HDL-64E S2 (KITTI's sensor), degrees, top first:
#: the upper block of 32 lasers from +2.0 to -8.33 deg at 1/3 deg, the lower block of 32 from
#: -8.83 to -24.33 deg at 1/2 deg (the manual's nominal values; each unit is calibrated).
HDL64E_ELEVATIONS_DEG: Tuple[float, ...] = tuple(
    [2.0 - k / 3.0 for k in range(32)] + [-8.0 - 5.0 / 6.0 - k / 2.0 for k in range(32)])


def sensor_preset(name: str, **overrides) -> SensorConfig:
    """Return the named preset, optionally with some fields overridden."""
    try:
        base = SENSOR_PRESETS[name]
    except KeyError:
        raise ValueError(f"unknown sensor preset {name!r}; known: {sorted(SENSOR_PRESETS)}") from None
    overrides = {k: v for k, v in overrides.items() if v is not None}
    return replace(base, **overrides) if overrides else base


# --- Registration evaluation protocol (DGR / HRegNet), spec section 8 -------------------------
#: A pair is a success when RTE < RTE_THRESHOLD_M and RRE < RRE_THRESHOLD_DEG.
RTE_THRESHOLD_M: float = 2.0
RRE_THRESHOLD_DEG: float = 5.0

#: Verification (benchmarks/verification_rates.py, the node's safety claim): a pose farther
#: than this from the reference is wrong, and publishing it as verified is a false accept.
#: Far tighter than the RR success thresholds above: a 2 m error is an RR success and a
#: broken odometry. The rotation bound is what the real references can rule on: on the real
#: HDL-32E drive (reference: chained GICP, 0.85 deg KISS-vs-GICP spread at gap 10) direct
#: gap-5/10 estimates differ from it by 1.0-2.0 deg in roll / pitch while scoring higher than
#: the reference pose itself (structure inliers 0.59 against 0.44 at frames 48-58).
WRONG_POSE_M: float = 0.5
WRONG_POSE_DEG: float = 2.5

#: The paper's KITTI pair protocol: target frame i, source frame i + PAPER_GAP.
PAPER_GAP: int = 10

#: KITTI odometry splits used by the paper.
KITTI_TRAIN_SEQS: Tuple[str, ...] = ("00", "01", "02", "03", "04", "05")
KITTI_VAL_SEQS: Tuple[str, ...] = ("06", "07")
KITTI_TEST_SEQS: Tuple[str, ...] = ("08", "09", "10")

#: KITTI odometry benchmark segment lengths (metres) for translational drift.
KITTI_DRIFT_SEGMENTS_M: Tuple[float, ...] = (100, 200, 300, 400, 500, 600, 700, 800)

#: Points farther than this (3D norm, metres) are not usable measurements of any LiDAR: a
#: cloud made of them is garbage, not a scan (they are dropped before counting min_points).
MAX_POINT_RANGE_M: float = 1000.0

#: HDL-64E nominal scan rate.
LIDAR_RATE_HZ: float = 10.0


@dataclass(frozen=True)
class Augmentation:
    """Training augmentation of the paper: random rotation of the source scan (degrees)."""

    yaw_deg: float = 45.0
    pitch_deg: float = 1.0
    roll_deg: float = 1.0


PAPER_AUGMENTATION = Augmentation()


@dataclass(frozen=True)
class OptimConfig:
    """The authors' optimiser and schedule (spec section 7)."""

    lr: float = 1e-3
    betas: Tuple[float, float] = (0.9, 0.999)
    weight_decay: float = 1e-4
    lr_decay: float = 0.7
    lr_decay_epochs: int = 13
    lr_floor: float = 1e-5
    batch_size: int = 8
    epochs: int = 300
