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


#: Sensor presets by name. KITTI HDL-64E and nuScenes 32-beam are from the paper.
SENSOR_PRESETS: Dict[str, SensorConfig] = {
    "kitti": SensorConfig(height=64, width=1792, fov_up_deg=2.0, fov_down_deg=-24.8),
    "nuscenes": SensorConfig(height=32, width=1792, fov_up_deg=10.0, fov_down_deg=-30.0),
    "vlp16": SensorConfig(height=16, width=1792, fov_up_deg=15.0, fov_down_deg=-15.0),
    "ouster64": SensorConfig(height=64, width=1024, fov_up_deg=16.6, fov_down_deg=-16.6),
}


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
