"""The simulator's configuration: ``SimConfig``, the layouts it names (``SCENES``) and the beam
table of its sensor (``beam_elevations``).

The leaf of the simulator's modules: it imports nothing from them, and each of them
(``sim_scene``, ``sim_sensor``, ``sim_drive``, ``sim_random``, ``simulate``) may import it.

Part of ``data/simulate.py`` (which re-exports the public names).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Tuple, Union

import numpy as np

from ..protocol import HDL64E_ELEVATIONS_DEG, LIDAR_RATE_HZ, SENSOR_PRESETS, SensorConfig

#: Scene layouts (``SimConfig.scene``); "random" draws one per seed.
SCENES: Tuple[str, ...] = ("street", "canyon", "grid", "suburb", "open")
_BEAM_INSET_DEG = 0.01   # beams sit this far inside the FOV limits (float round-off safety)


def beam_elevations(sensor: SensorConfig, profile: Union[float, str, None] = None
                    ) -> np.ndarray:
    """Beam elevations (H,) radians, row 0 at the top, strictly decreasing, inside the FOV.

    ``profile`` a in (0, 1]: elevation = up - span * (a u + (1 - a) u^2), u = row / (H - 1);
    a = 1 is uniform, a = 0.6 puts about 40 % of the span in the upper half of the beams
    (the HDL-64E's two laser blocks). None: 0.6 for 64 beams, else 1. "hdl64e": the HDL-64E
    S2's nominal laser table (``protocol.HDL64E_ELEVATIONS_DEG``, 64 beams), kept inside the
    sensor's FOV.
    """
    H = sensor.height
    if isinstance(profile, str):
        if profile != "hdl64e":
            raise ValueError(f"beam_profile {profile!r}: the only named table is 'hdl64e'")
        if H != len(HDL64E_ELEVATIONS_DEG):
            raise ValueError(f"beam_profile 'hdl64e' has {len(HDL64E_ELEVATIONS_DEG)} beams; "
                             f"this sensor has {H}")
        el = np.clip(np.asarray(HDL64E_ELEVATIONS_DEG),
                     sensor.fov_down_deg + _BEAM_INSET_DEG, sensor.fov_up_deg - _BEAM_INSET_DEG)
        if not (np.diff(el) < 0).all():
            raise ValueError("the HDL-64E table does not fit this sensor's FOV "
                             f"({sensor.fov_down_deg} .. {sensor.fov_up_deg} deg)")
        return np.radians(el)
    a = (0.6 if H == 64 else 1.0) if profile is None else float(profile)
    up = sensor.fov_up_deg - _BEAM_INSET_DEG
    down = sensor.fov_down_deg + _BEAM_INSET_DEG
    u = np.linspace(0.0, 1.0, H)
    return np.radians(up - (up - down) * (a * u + (1.0 - a) * u * u))


@dataclass(frozen=True)
class SimConfig:
    """Everything the simulator draws from. Defaults: KITTI-like HDL-64E at 10 Hz in a city street.

    Attributes:
        seed: scene, drive and noise seed.
        frames: number of scans N.
        sensor: beams (height), columns per revolution (width) and vertical FOV; its
            ``max_range``/``min_range`` are projection settings and are not used here.
        mount_height: sensor height above the ground, metres.
        noise_std: Gaussian range noise (1 sigma), metres.
        dropout: fraction of returns removed at random, in [0, 1).
        beam_dropout: chance, per beam and scan, that a whole laser returns nothing, in
            [0, 1) (0 by default).
        max_range: no return beyond this range (3D), metres.
        speed_min, speed_max: ego speed limits, m/s; speed_typical: mean cruising speed.
        max_accel, max_decel, max_lateral_accel: drive dynamics, m/s^2.
        stop_prob: chance that a new speed target is a stop (speed_min).
        moving_cars_per_km: traffic density per lane (3 traffic lanes beside the ego lane).
        terrain_amplitude: amplitude scale of the terrain undulation, metres (0: flat).
        beam_profile: elevation spacing, 1.0 = uniform, < 1 denser near the top;
            None: 0.6 (HDL-64E-like) for 64 beams, uniform otherwise; "hdl64e": the real
            HDL-64E S2 laser table (64 beams).
        rate_hz: scan rate (frame period = 1 / rate_hz).
        mount_roll_deg, mount_pitch_deg: fixed tilt of the sensor on the vehicle, degrees.
        intensity_range_m: intensity falls off as 1 / (1 + (r / intensity_range_m)^2);
            0 = no falloff.
        min_intensity: weak returns (dark paint, far grazing surfaces) below this intensity
            are lost, with a chance growing as the intensity falls; 0 = none lost.
        scene: layout of the world (``SCENES``): "street" (the original city street, the
            default), "canyon" (tall facades close to the road), "grid" (blocks with
            right-angle turns at intersections), "suburb" (low houses behind fences, gardens,
            bushes), "open" (open road, few buildings, vegetation, faster and hillier), or
            "random" (one of them per seed). The layouts other than "street" add, each in
            its own measure (``SceneStyle``), kerbs, fences, bushes, foliage and fences that
            rays partly pass through, and glass windows that return nothing.
        randomize: draw the sensor and drive settings per seed (domain randomisation): range
            noise, dropouts, per-beam dropouts, beam table (64-beam sensors: the HDL-64E table
            or a spacing in [0.5, 0.8]), mount height and tilt, terrain amplitude, intensity
            falloff and weak-return loss, acceleration, braking, lateral acceleration (yaw
            rates up to about 35 deg/s in the sharpest turns), stops and traffic. The drawn
            values replace the config's own (``Simulator.config`` holds what was used).
    """

    seed: int = 0
    frames: int = 100
    sensor: SensorConfig = SENSOR_PRESETS["kitti"]
    mount_height: float = 1.73
    noise_std: float = 0.02
    dropout: float = 0.07
    beam_dropout: float = 0.0
    max_range: float = 100.0
    speed_min: float = 0.0
    speed_max: float = 15.0
    speed_typical: float = 9.0
    max_accel: float = 2.0
    max_decel: float = 3.0
    max_lateral_accel: float = 2.0
    stop_prob: float = 0.05
    moving_cars_per_km: float = 10.0
    terrain_amplitude: float = 0.6
    beam_profile: Union[float, str, None] = None
    rate_hz: float = LIDAR_RATE_HZ
    mount_roll_deg: float = 0.0
    mount_pitch_deg: float = 0.0
    intensity_range_m: float = 0.0
    min_intensity: float = 0.0
    scene: str = "street"
    randomize: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.sensor, SensorConfig):
            raise ValueError(f"sensor must be a SensorConfig, got {type(self.sensor).__name__}")
        checks = [
            (self.frames >= 1, f"frames must be >= 1, got {self.frames}"),
            (self.mount_height > 0, f"mount_height must be positive, got {self.mount_height}"),
            (self.noise_std >= 0, f"noise_std must be >= 0, got {self.noise_std}"),
            (0 <= self.dropout < 1, f"dropout must be in [0, 1), got {self.dropout}"),
            (0 <= self.beam_dropout < 1,
             f"beam_dropout must be in [0, 1), got {self.beam_dropout}"),
            (self.max_range > 1, f"max_range must be > 1 m, got {self.max_range}"),
            (0 <= self.speed_min <= self.speed_max,
             f"need 0 <= speed_min <= speed_max, got {self.speed_min}, {self.speed_max}"),
            (self.speed_max <= 60, f"speed_max {self.speed_max} m/s is not a street speed"),
            (min(self.max_accel, self.max_decel, self.max_lateral_accel) > 0,
             "accelerations must be positive"),
            (0 <= self.stop_prob <= 1, f"stop_prob must be in [0, 1], got {self.stop_prob}"),
            (self.moving_cars_per_km >= 0, "moving_cars_per_km must be >= 0"),
            (self.terrain_amplitude >= 0, "terrain_amplitude must be >= 0"),
            (self.beam_profile is None or self.beam_profile == "hdl64e"
             or (not isinstance(self.beam_profile, str) and 0 < self.beam_profile <= 1),
             f"beam_profile must be in (0, 1] or 'hdl64e', got {self.beam_profile!r}"),
            (self.rate_hz > 0, f"rate_hz must be positive, got {self.rate_hz}"),
            (abs(self.mount_roll_deg) <= 10 and abs(self.mount_pitch_deg) <= 10,
             "mount tilt must be within +-10 degrees"),
            (self.intensity_range_m >= 0, "intensity_range_m must be >= 0"),
            (0 <= self.min_intensity < 1, f"min_intensity must be in [0, 1), got "
                                          f"{self.min_intensity}"),
            (self.scene in SCENES + ("random",),
             f"scene must be one of {', '.join(SCENES + ('random',))}, got {self.scene!r}"),
            (self.sensor.fov_up_deg < 90 and self.sensor.fov_down_deg > -90,
             "sensor FOV must lie within (-90, 90) degrees"),
        ]
        for ok, msg in checks:
            if not ok:
                raise ValueError(msg)
        if self.beam_profile == "hdl64e":
            beam_elevations(self.sensor, "hdl64e")   # 64 beams inside this sensor's FOV
