"""Synthetic spinning LiDAR in a procedural street: the project's built-in data.

A vehicle drives a smooth road (straights, clothoid-eased arcs, speed changes, gentle pitch and
roll from an undulating terrain and the suspension) through a street scene generated along the
whole road from the seed: building facades on both sides with gaps, poles, trees (trunk cylinder
plus ellipsoid crown), parked cars and moving cars (outliers for registration). A multi-beam
spinning LiDAR (HDL-64E-like non-uniform elevations by default) mounted at ``mount_height`` is
ray-cast against the scene with vectorised numpy: a Newton solve against the terrain height
field, the slab method for boxes, closed forms for vertical cylinders and ellipsoids. Each
object is tested only against the rays of its angular footprint (a conservative azimuth x
elevation window, widened by the sensor's tilt), and the nearest hit wins.

Frames (all right-handed, metres):
    world   z up; the road starts near the origin.
    sensor  the LiDAR frame of REP-103 (x forward, y left, z up).
``Simulator.world_poses[i]`` maps sensor-i points into the world; ``Simulator.poses_lidar[i]``
is the same relative to frame 0 (identity at frame 0), the KITTI LiDAR-frame ground truth, so
``poses_lidar[i]^-1 @ poses_lidar[j]`` maps points of scan j into scan i's frame.

Determinism: everything is a function of ``SimConfig`` (seed included). ``scan(i)`` draws its
noise from a generator seeded by ``(seed, i)``, so scans can be generated in any order. A longer
sequence of the same seed starts with the same drive (poses identical) and, save for objects
near a place where the longer road crosses itself, the same scans.

Layouts and domain randomisation (``SimConfig.scene``, ``SimConfig.randomize``): besides the
original street, urban canyons, block grids with right-angle turns, suburbs and open roads, with
kerbs, fences, bushes, foliage and fences that rays partly pass through, glass windows and weak
returns that come back empty; per seed, the sensor (noise, dropouts, beam table, mount height and
tilt) and the drive (acceleration, braking, turn rates, stops, traffic). Every draw has a random
stream of its own, so the original street's seeds give the same data as before.

Speed: about 0.06-0.2 s per full-resolution KITTI scan (64 x 1792 rays) on two shared CPU cores.
"""
from __future__ import annotations

import json
import math
import os
import re
from dataclasses import asdict, dataclass, fields, replace
from pathlib import Path
from typing import List, Optional, Tuple, Union

import numpy as np
from scipy.spatial import cKDTree

from ..fileio import atomic_write
from ..geometry import euler_to_matrix, invert_transform, make_transform
from ..protocol import HDL64E_ELEVATIONS_DEG, LIDAR_RATE_HZ, SENSOR_PRESETS, SensorConfig
from .kitti import lidar_to_cam_poses, write_calib, write_poses, write_scan

#: Surface class of each returned point (``Simulator.scan_with_labels``), index = label value.
SURFACE_CLASSES: Tuple[str, ...] = (
    "ground", "building", "pole", "trunk", "crown", "parked_car", "moving_car", "bush", "fence",
    "kerb")
(GROUND, BUILDING, POLE, TRUNK, CROWN, PARKED_CAR, MOVING_CAR, BUSH, FENCE,
 KERB) = range(len(SURFACE_CLASSES))
#: Labels of surfaces that do not move (everything but moving cars).
STATIC_LABELS: Tuple[int, ...] = (GROUND, BUILDING, POLE, TRUNK, CROWN, PARKED_CAR, BUSH, FENCE,
                                  KERB)
#: Scene layouts (``SimConfig.scene``); "random" draws one per seed.
SCENES: Tuple[str, ...] = ("street", "canyon", "grid", "suburb", "open")

# Street cross-section (lateral offset from the road centre line, metres; left positive).
_EGO_LANE = -1.75
#: (lateral offset, direction along the road) of the lanes moving cars drive in.
_TRAFFIC_LANES = ((-5.25, +1.0), (1.75, -1.0), (5.25, -1.0))
_ROAD_PRE = 150.0        # road (and scene) before the start, metres
_ROAD_POST = 200.0       # road beyond the farthest reachable point
_ROAD_DS = 0.25          # centre-line sampling step
_SIM_DT = 0.02           # speed integration step, seconds
_BEAM_INSET_DEG = 0.01   # beams sit this far inside the FOV limits (float round-off safety)
_TRAFFIC_SPEED = (6.0, 14.0)   # lane speeds of the moving cars, m/s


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


def default_calibration() -> np.ndarray:
    """A KITTI-like velodyne -> camera ``Tr`` (4, 4).

    Camera z forward = LiDAR x, camera x right = -LiDAR y, camera y down = -LiDAR z, then a
    small rotation (a few tenths of a degree) and KITTI's offset of a few centimetres.
    """
    axes = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    tweak = euler_to_matrix(0.0041, -0.0072, 0.0005)
    return make_transform(tweak @ axes, [-0.0120, -0.0540, -0.2920])


def normalize_seq(seq) -> str:
    """A KITTI sequence id ('0'..'99', int or str) -> two digits; ValueError otherwise."""
    s = str(seq).strip()
    if not re.fullmatch(r"\d{1,2}", s):
        raise ValueError(f"bad sequence id {seq!r}: expected one or two digits (e.g. 00, 7, 21)")
    return f"{int(s):02d}"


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


# ------------------------------------------------------------------------------------------------
# Scene layouts and domain randomisation
# ------------------------------------------------------------------------------------------------

Range = Tuple[float, float]


@dataclass(frozen=True)
class SceneStyle:
    """What a layout varies: road shape, building rows and clutter. Defaults: the "street".

    Ranges are (low, high) of uniform draws; lateral offsets are from the road centre line.
    """

    layout: str = "street"
    # road: a share of gentle bends, the rest sharp turns of these radii and angles
    gentle_prob: float = 0.5
    sharp_radius: Range = (25.0, 120.0)
    sharp_angle_deg: Range = (30.0, 95.0)
    sharp_ramp: Range = (8.0, 25.0)
    straight: Range = (30.0, 200.0)
    terrain_wavelength: Range = (150.0, 400.0)
    # buildings: rows of facades with gaps
    building_gap_prob: float = 0.25
    building_length: Range = (8.0, 35.0)
    building_depth: Range = (8.0, 20.0)
    building_height: Range = (4.0, 22.0)
    building_setback: Range = (13.0, 20.0)
    building_clearance: float = 11.0
    window_prob: float = 0.0         # chance that a building's facades have glass windows
    parked_gap_prob: float = 0.3
    pole_spacing: Range = (20.0, 45.0)
    tree_offset: Range = (10.5, 12.5)
    tree_spacing: Range = (5.0, 30.0)
    # clutter the original street does not have
    bushes_per_100m: float = 0.0     # per side
    bush_offset: Range = (9.5, 20.0)
    fence_prob: float = 0.0          # chance per 30-100 m stretch and side
    fence_offset: Range = (11.0, 12.5)
    kerbs: bool = False
    porosity: float = 0.0            # chance that a ray passes through foliage or a fence


#: The layouts besides "street" (which is ``SceneStyle()``): keyword overrides.
_LAYOUTS = {
    "canyon": dict(gentle_prob=0.6, sharp_radius=(15.0, 40.0), sharp_angle_deg=(60.0, 95.0),
                   sharp_ramp=(5.0, 12.0), straight=(40.0, 150.0), building_gap_prob=0.08,
                   building_length=(15.0, 50.0), building_depth=(10.0, 25.0),
                   building_height=(10.0, 40.0), building_setback=(10.5, 12.5),
                   building_clearance=9.8, window_prob=0.7, tree_spacing=(20.0, 60.0),
                   pole_spacing=(15.0, 35.0), kerbs=True, porosity=0.3),
    "grid": dict(gentle_prob=0.3, sharp_radius=(9.0, 20.0), sharp_angle_deg=(80.0, 95.0),
                 sharp_ramp=(3.0, 8.0), straight=(30.0, 120.0), building_gap_prob=0.3,
                 building_length=(8.0, 30.0), building_depth=(8.0, 18.0),
                 building_height=(5.0, 25.0), building_setback=(11.5, 16.0),
                 building_clearance=10.5, window_prob=0.5, bushes_per_100m=1.0,
                 fence_prob=0.2, kerbs=True, porosity=0.4),
    "suburb": dict(gentle_prob=0.6, sharp_radius=(15.0, 60.0), sharp_ramp=(5.0, 15.0),
                   straight=(40.0, 200.0), building_gap_prob=0.45,
                   building_length=(8.0, 18.0), building_depth=(8.0, 14.0),
                   building_height=(3.0, 9.0), building_setback=(16.0, 35.0),
                   building_clearance=13.0, window_prob=0.3, parked_gap_prob=0.5,
                   pole_spacing=(25.0, 60.0), tree_offset=(11.0, 16.0),
                   tree_spacing=(4.0, 20.0), bushes_per_100m=6.0, bush_offset=(9.5, 25.0),
                   fence_prob=0.6, fence_offset=(12.0, 15.0), kerbs=True, porosity=0.5),
    "open": dict(gentle_prob=0.8, sharp_radius=(30.0, 150.0), sharp_angle_deg=(15.0, 70.0),
                 straight=(80.0, 300.0), terrain_wavelength=(80.0, 300.0),
                 building_gap_prob=0.85, building_length=(10.0, 40.0),
                 building_depth=(10.0, 30.0), building_height=(4.0, 12.0),
                 building_setback=(25.0, 60.0), building_clearance=20.0, window_prob=0.1,
                 parked_gap_prob=0.9, pole_spacing=(30.0, 80.0), tree_offset=(11.0, 25.0),
                 tree_spacing=(8.0, 50.0), bushes_per_100m=10.0, bush_offset=(9.5, 35.0),
                 fence_prob=0.4, fence_offset=(10.5, 14.0), porosity=0.5),
}


def _draw_style(cfg: SimConfig) -> Tuple[SceneStyle, dict]:
    """The layout of ``cfg.scene`` and, with ``cfg.randomize``, the drawn config overrides.

    Draws come from a stream of their own ([seed, 20]), so a "street" config without
    randomisation is exactly the original simulator.
    """
    if cfg.scene == "street" and not cfg.randomize:
        return SceneStyle(), {}
    rng = np.random.default_rng([int(cfg.seed), 20])
    layout = SCENES[int(rng.integers(len(SCENES)))] if cfg.scene == "random" else cfg.scene
    style = SceneStyle(layout=layout, **_LAYOUTS.get(layout, {}))
    if not cfg.randomize:
        return style, {}
    u = rng.uniform
    over = dict(
        noise_std=u(0.01, 0.035), dropout=u(0.02, 0.12),
        beam_dropout=u(0.0, 0.03) if rng.random() < 0.5 else 0.0,
        mount_height=u(1.5, 2.1),
        mount_roll_deg=float(np.clip(rng.normal(0.0, 1.0), -2.5, 2.5)),
        mount_pitch_deg=float(np.clip(rng.normal(0.0, 1.0), -2.5, 2.5)),
        terrain_amplitude=u(0.0, 2.5), intensity_range_m=u(30.0, 120.0),
        min_intensity=u(0.0, 0.08), max_accel=u(1.5, 3.5), max_decel=u(2.0, 6.0),
        max_lateral_accel=u(2.0, 4.0), stop_prob=u(0.02, 0.12),
        moving_cars_per_km=u(0.0, 25.0))
    if layout == "open":
        over.update(speed_typical=u(10.0, 17.0), speed_max=max(cfg.speed_max, 20.0))
    else:
        over.update(speed_typical=u(5.0, 12.0))
    hdl = rng.random() < 0.5
    spacing = u(0.5, 0.8)
    if cfg.beam_profile is None and cfg.sensor.height == len(HDL64E_ELEVATIONS_DEG):
        over["beam_profile"] = "hdl64e" if hdl else spacing
        try:
            beam_elevations(cfg.sensor, "hdl64e")
        except ValueError:                      # the table does not fit this FOV
            over["beam_profile"] = spacing
    return style, over


# ------------------------------------------------------------------------------------------------
# World: terrain, road, ego drive
# ------------------------------------------------------------------------------------------------


class _Terrain:
    """Ground height z = g(x, y): a sum of three long-wavelength sinusoids."""

    def __init__(self, rng: np.random.Generator, amplitude: float,
                 wavelength: Range = (150.0, 400.0)):
        n = 3
        self.A = amplitude * rng.uniform(0.4, 1.0, n)
        lam = rng.uniform(*wavelength, n)
        ang = rng.uniform(0.0, 2 * math.pi, n)
        self.kx = 2 * math.pi / lam * np.cos(ang)
        self.ky = 2 * math.pi / lam * np.sin(ang)
        self.phi = rng.uniform(0.0, 2 * math.pi, n)

    def height(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        x, y = np.asarray(x, float), np.asarray(y, float)
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.phi
        return np.sin(arg) @ self.A

    def height_grad(self, x, y) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """g, dg/dx, dg/dy at (x, y) (same shape as x)."""
        x, y = np.asarray(x, float), np.asarray(y, float)
        arg = x[..., None] * self.kx + y[..., None] * self.ky + self.phi
        c = np.cos(arg) * self.A
        return np.sin(arg) @ self.A, c @ self.kx, c @ self.ky

    def intersect(self, o: np.ndarray, d: np.ndarray, t_max: float) -> np.ndarray:
        """Ray / terrain hits. o (3,), d (R, 3) unit directions -> t (R,), inf where none.

        Newton's method on f(t) = o_z + t d_z - g(o + t d), started from the tangent plane
        under the sensor and iterated on the not yet converged rays only; a hit is kept where
        it converged (|f| < 10 um) onto the surface from above, within t_max.
        """
        g0, gx0, gy0 = self.height_grad(o[0], o[1])
        denom = gx0 * d[:, 0] + gy0 * d[:, 1] - d[:, 2]      # > 0: ray approaches the plane
        t = np.full(len(d), np.inf)
        idx = np.nonzero(denom > 1e-4)[0]
        if idx.size == 0:
            return t
        dz = d[idx, 2]
        # along the ray the phase of each sinusoid is c0 + t w
        w = d[idx, 0:1] * self.kx + d[idx, 1:2] * self.ky     # (R', n)
        c0 = o[0] * self.kx + o[1] * self.ky + self.phi      # (n,)
        tt = np.minimum((o[2] - g0) / denom[idx], 4.0 * t_max)
        for _ in range(10):
            arg = c0 + tt[:, None] * w
            f = o[2] + tt * dz - np.sin(arg) @ self.A
            fp = dz - (np.cos(arg) * w) @ self.A
            done = np.abs(f) < 1e-5
            good = done & (fp < 0) & (tt > 0) & (tt <= t_max)
            t[idx[good]] = tt[good]
            step = tt - f / np.minimum(fp, -1e-6)
            live = ~done & (step > 0) & (step < 4.0 * t_max)
            idx, dz, w, tt = idx[live], dz[live], w[live], step[live]
            if idx.size == 0:
                break
        return t


class _Road:
    """Centre line sampled every ``_ROAD_DS`` m: arc length s, position, heading, curvature.

    Curvature is piecewise linear in s (straights, arcs, linear ramps between them), so the
    heading is smooth.
    """

    def __init__(self, rng: np.random.Generator, length: float, style: SceneStyle = SceneStyle()):
        ks, kk = [-_ROAD_PRE, rng.uniform(20.0, 120.0)], [0.0, 0.0]
        s = ks[-1]
        while s < length:
            gentle = rng.random() < style.gentle_prob
            R = rng.uniform(150.0, 500.0) if gentle else rng.uniform(*style.sharp_radius)
            angle = math.radians(rng.uniform(5.0, 25.0) if gentle
                                 else rng.uniform(*style.sharp_angle_deg))
            k = rng.choice([-1.0, 1.0]) / R
            ramp = rng.uniform(8.0, 25.0) if gentle else rng.uniform(*style.sharp_ramp)
            arc = max(angle * R - ramp, 0.0)
            ks += [s + ramp, s + ramp + arc, s + 2 * ramp + arc]
            kk += [k, k, 0.0]
            s += 2 * ramp + arc
            s += rng.uniform(*style.straight)
            ks.append(s)
            kk.append(0.0)
        self.s = np.arange(-_ROAD_PRE, length + _ROAD_DS, _ROAD_DS)
        self.kappa = np.interp(self.s, ks, kk)
        dtheta = 0.5 * (self.kappa[1:] + self.kappa[:-1]) * _ROAD_DS
        theta = np.concatenate([[0.0], np.cumsum(dtheta)])
        theta -= np.interp(0.0, self.s, theta)
        self.theta = theta
        c, sn = np.cos(theta), np.sin(theta)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * _ROAD_DS)])
        y = np.concatenate([[0.0], np.cumsum(0.5 * (sn[1:] + sn[:-1]) * _ROAD_DS)])
        self.x = x - np.interp(0.0, self.s, x)
        self.y = y - np.interp(0.0, self.s, y)
        # balanced_tree=False: scipy's median build crashed (segfault) on this road in a
        # process whose thread flushes denormals (registrar.flush_denormals, the network's
        # set-up); the sliding-midpoint build answers the same exact queries
        self.tree = cKDTree(np.stack([self.x, self.y], 1), balanced_tree=False)

    @property
    def s_min(self) -> float:
        return float(self.s[0])

    @property
    def s_max(self) -> float:
        return float(self.s[-1])

    def at(self, s, offset=0.0) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Point at arc length s and lateral offset (left positive) -> x, y, heading."""
        th = np.interp(s, self.s, self.theta)
        x = np.interp(s, self.s, self.x) - np.sin(th) * offset
        y = np.interp(s, self.s, self.y) + np.cos(th) * offset
        return x, y, th

    def clearance(self, xy: np.ndarray) -> np.ndarray:
        """Distance (...,) from points (..., 2) to the nearest centre-line sample."""
        d, _ = self.tree.query(xy.reshape(-1, 2))
        return d.reshape(xy.shape[:-1])


# ------------------------------------------------------------------------------------------------
# Scene objects
# ------------------------------------------------------------------------------------------------


@dataclass
class Boxes:
    """Yaw-oriented boxes (K objects): world centre (K, 3), half extents (K, 3), yaw (K,)."""

    center: np.ndarray
    half: np.ndarray
    yaw: np.ndarray
    label: np.ndarray
    albedo: np.ndarray
    ident: Optional[np.ndarray] = None   # (K,) stable ids (moving cars: index in the traffic)
    glass: Optional[np.ndarray] = None   # (K,) bool: facades with glass windows (None: none)

    def __len__(self) -> int:
        return len(self.yaw)

    def surface_distance(self, p: np.ndarray, per_box: bool = False) -> np.ndarray:
        """Unsigned distance from world points (P, 3) to the box surfaces.

        Returns (P,) to the nearest box, or (P, K) to each box with ``per_box``.
        """
        if len(self) == 0:
            return np.full((len(p), 0) if per_box else len(p), np.inf)
        q = p[:, None, :] - self.center[None]
        c, s = np.cos(self.yaw)[None], np.sin(self.yaw)[None]
        ql = np.stack([c * q[..., 0] + s * q[..., 1], -s * q[..., 0] + c * q[..., 1], q[..., 2]],
                      -1)
        e = np.abs(ql) - self.half[None]
        outside = np.linalg.norm(np.maximum(e, 0.0), axis=-1)
        inside = np.minimum(e.max(-1), 0.0)
        d = np.abs(outside + inside)
        return d if per_box else d.min(1)


@dataclass
class _Cylinders:
    """Vertical cylinders: axis xy (K, 2), radius, bottom z0, top z1 (K,)."""

    xy: np.ndarray
    radius: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    label: np.ndarray
    albedo: np.ndarray


@dataclass
class _Ellipsoids:
    """Axis-aligned ellipsoids: centre (K, 3), radii (K, 3) with rx == ry."""

    center: np.ndarray
    radii: np.ndarray
    label: np.ndarray
    albedo: np.ndarray


@dataclass
class _Traffic:
    """Moving cars: arc length at t = 0, signed speed along s, lane offset, half size."""

    s0: np.ndarray
    speed: np.ndarray
    offset: np.ndarray
    half: np.ndarray
    albedo: np.ndarray


def _stack_boxes(rows: List[Tuple], label: int) -> Boxes:
    if not rows:
        return Boxes(np.zeros((0, 3)), np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int8),
                     np.zeros(0))
    a = np.asarray(rows, float)
    return Boxes(a[:, 0:3], a[:, 3:6], a[:, 6], np.full(len(a), label, np.int8), a[:, 7])


def _concat_boxes(parts: List[Boxes]) -> Boxes:
    out = Boxes(*(np.concatenate([getattr(p, f) for p in parts])
                  for f in ("center", "half", "yaw", "label", "albedo")))
    if any(p.glass is not None for p in parts):
        out.glass = np.concatenate([p.glass if p.glass is not None else np.zeros(len(p), bool)
                                    for p in parts])
    return out


def _take(objs, idx: np.ndarray):
    """The subset idx of an object table (every array field indexed; None fields kept)."""
    return replace(objs, **{f.name: getattr(objs, f.name)[idx] for f in fields(objs)
                            if getattr(objs, f.name) is not None})


class _Index:
    """Horizontal KD-tree over object centres: the objects that can be within range of a point."""

    def __init__(self, xy: np.ndarray, radius: np.ndarray):
        self.tree = cKDTree(xy, balanced_tree=False) if len(xy) else None   # see Road
        self.reach = float(radius.max()) if len(radius) else 0.0

    def near(self, p: np.ndarray, max_range: float) -> np.ndarray:
        if self.tree is None:
            return np.zeros(0, np.int64)
        idx = self.tree.query_ball_point(p[:2], max_range + self.reach)
        return np.sort(np.asarray(idx, np.int64))


def _box_footprint(cx, cy, yaw, hx, hy) -> np.ndarray:
    """Corners, edge midpoints and centre of a box footprint -> (9, 2)."""
    u = np.array([-1, 0, 1, -1, 1, -1, 0, 1, 0], float) * hx
    v = np.array([-1, -1, -1, 1, 1, 0, 1, 0, 0], float) * hy
    c, s = math.cos(yaw), math.sin(yaw)
    return np.stack([cx + c * u - s * v, cy + s * u + c * v], 1)


def _build_scene(seed: int, road: _Road, terrain: _Terrain, cfg: SimConfig,
                 st: SceneStyle = SceneStyle()):
    """Static boxes, cylinders, ellipsoids and the traffic along the whole road."""
    s_lo, s_hi = road.s_min + 5.0, road.s_max - 5.0
    buildings, parked, poles, trunks, crowns = [], [], [], [], []
    glass, bushes, fences, kerbs = [], [], [], []
    for side_i, side in enumerate((-1.0, 1.0)):
        # Buildings: a row of facades with gaps (side streets, open lots).
        rng = np.random.default_rng([seed, 4, side_i])
        rng_glass = np.random.default_rng([seed, 21, side_i])
        s = s_lo
        while s < s_hi:
            if rng.random() < st.building_gap_prob:
                s += rng.uniform(6.0, 25.0)
                continue
            L, depth = rng.uniform(*st.building_length), rng.uniform(*st.building_depth)
            height = rng.uniform(*st.building_height)
            setback = rng.uniform(*st.building_setback)
            albedo = rng.uniform(0.15, 0.6)
            sc = s + L / 2
            x, y, th = road.at(sc, side * (setback + depth / 2))
            has_glass = st.window_prob > 0 and rng_glass.random() < st.window_prob
            if (road.clearance(_box_footprint(x, y, th, L / 2, depth / 2)).min()
                    > st.building_clearance):
                g = terrain.height(x, y)
                bottom = g - 1.0 - 0.08 * L
                top = g + height
                buildings.append((x, y, (bottom + top) / 2, L / 2, depth / 2, (top - bottom) / 2,
                                  th, albedo))
                glass.append(has_glass)
            s += L + rng.uniform(0.0, 2.0)
        # Parked cars in the parking lane.
        rng = np.random.default_rng([seed, 5, side_i])
        s = s_lo
        while s < s_hi:
            if rng.random() < st.parked_gap_prob:
                s += rng.uniform(5.0, 30.0)
                continue
            L, W = rng.uniform(3.8, 4.9), rng.uniform(1.65, 1.9)
            Hc = rng.uniform(2.0, 2.4) if rng.random() < 0.1 else rng.uniform(1.35, 1.65)
            x, y, th = road.at(s + L / 2, side * rng.uniform(8.2, 8.8))
            yaw = th + rng.normal(0.0, math.radians(2.0)) + (math.pi if rng.random() < 0.5 else 0.0)
            albedo = rng.uniform(0.1, 0.9)
            if road.clearance(_box_footprint(x, y, yaw, L / 2, W / 2)).min() > 7.0:
                g = terrain.height(x, y)
                bottom, top = g - 0.3, g + Hc
                parked.append((x, y, (bottom + top) / 2, L / 2, W / 2, (top - bottom) / 2, yaw,
                               albedo))
            s += L + rng.uniform(0.6, 3.0)
        # Poles (street lights, signs).
        rng = np.random.default_rng([seed, 6, side_i])
        s = s_lo + rng.uniform(0.0, 30.0)
        while s < s_hi:
            x, y, _ = road.at(s, side * rng.uniform(9.6, 10.2))
            r, h = rng.uniform(0.08, 0.16), rng.uniform(5.0, 9.0)
            if road.clearance(np.array([x, y])) > 9.0:
                g = terrain.height(x, y)
                poles.append((x, y, r, g - 0.5, g + h, rng.uniform(0.4, 0.7)))
            s += rng.uniform(*st.pole_spacing)
        # Trees: trunk cylinder + ellipsoid crown.
        rng = np.random.default_rng([seed, 7, side_i])
        s = s_lo + rng.uniform(0.0, 10.0)
        while s < s_hi:
            x, y, _ = road.at(s, side * rng.uniform(*st.tree_offset))
            r, h = rng.uniform(0.12, 0.3), rng.uniform(1.8, 3.5)
            rh, rv = rng.uniform(1.2, 3.2), rng.uniform(1.2, 3.0)
            if road.clearance(np.array([x, y])) > 9.5:
                g = terrain.height(x, y)
                trunks.append((x, y, r, g - 0.5, g + h + 0.3 * rv, rng.uniform(0.25, 0.4)))
                crowns.append((x, y, g + h + 0.7 * rv, rh, rh, rv, rng.uniform(0.08, 0.2)))
            s += (rng.uniform(*st.tree_spacing) if rng.random() < 0.8
                  else rng.uniform(30.0, 80.0))
        _clutter(seed, side_i, side, road, terrain, st, bushes, fences, kerbs)

    parts = [_stack_boxes(buildings, BUILDING), _stack_boxes(parked, PARKED_CAR)]
    if fences or kerbs:
        parts += [_stack_boxes(fences, FENCE), _stack_boxes(kerbs, KERB)]
    boxes = _concat_boxes(parts)
    if any(glass):
        boxes.glass = np.zeros(len(boxes), bool)
        boxes.glass[:len(glass)] = glass
    cyl_rows = [(*p, POLE) for p in poles] + [(*t, TRUNK) for t in trunks]
    a = np.asarray(cyl_rows, float).reshape(-1, 7)
    cylinders = _Cylinders(a[:, 0:2], a[:, 2], a[:, 3], a[:, 4], a[:, 6].astype(np.int8), a[:, 5])
    e = np.asarray([(*c, CROWN) for c in crowns] + [(*b, BUSH) for b in bushes],
                   float).reshape(-1, 8)
    ellipsoids = _Ellipsoids(e[:, 0:3], e[:, 3:6], e[:, 7].astype(np.int8), e[:, 6])

    # Traffic: per lane one speed (no overtaking within a lane), cars spaced along the road.
    s0, speed, offset, half, albedo = [], [], [], [], []
    mean_gap = 1000.0 / cfg.moving_cars_per_km if cfg.moving_cars_per_km > 0 else None
    for lane_i, (lane_off, direction) in enumerate(_TRAFFIC_LANES):
        if mean_gap is None:
            break
        rng = np.random.default_rng([seed, 8, lane_i])
        v = rng.uniform(*_TRAFFIC_SPEED)
        s = road.s_min + rng.exponential(mean_gap)
        while s < road.s_max:
            s0.append(s)
            speed.append(direction * v)
            offset.append(lane_off + rng.normal(0.0, 0.15))
            half.append((rng.uniform(1.9, 2.45), rng.uniform(0.82, 0.95), rng.uniform(0.68, 0.85)))
            albedo.append(rng.uniform(0.1, 0.9))
            s += 8.0 + rng.exponential(mean_gap)
    traffic = _Traffic(np.asarray(s0, float), np.asarray(speed, float), np.asarray(offset, float),
                       np.asarray(half, float).reshape(-1, 3), np.asarray(albedo, float))
    return boxes, cylinders, ellipsoids, traffic


def _clutter(seed: int, side_i: int, side: float, road: _Road, terrain: _Terrain,
             st: SceneStyle, bushes: list, fences: list, kerbs: list) -> None:
    """Append one side's bushes (ellipsoid rows), fences and kerbs (box rows) of the layout.

    Each kind draws from a stream of its own, so the original street objects stay as they were.
    """
    s_lo, s_hi = road.s_min + 5.0, road.s_max - 5.0
    if st.bushes_per_100m > 0:
        rng = np.random.default_rng([seed, 22, side_i])
        n = rng.poisson(st.bushes_per_100m * (s_hi - s_lo) / 100.0)
        for s in np.sort(rng.uniform(s_lo, s_hi, n)):
            x, y, _ = road.at(s, side * rng.uniform(*st.bush_offset))
            rh, rv = rng.uniform(0.4, 1.6), rng.uniform(0.4, 1.2)
            if road.clearance(np.array([x, y])) > 8.5 + rh:
                g = terrain.height(x, y)
                bushes.append((x, y, g + 0.6 * rv, rh, rh, rv, rng.uniform(0.08, 0.25)))
    if st.fence_prob > 0:
        rng = np.random.default_rng([seed, 23, side_i])
        s = s_lo
        while s < s_hi:
            run = rng.uniform(30.0, 100.0)
            if rng.random() < st.fence_prob:
                off, h = rng.uniform(*st.fence_offset), rng.uniform(1.0, 2.0)
                albedo = rng.uniform(0.2, 0.6)
                for s0 in np.arange(s, min(s + run, s_hi) - 4.0, 4.0):
                    x, y, th = road.at(s0 + 2.0, side * off)
                    if road.clearance(_box_footprint(x, y, th, 2.0, 0.03)).min() > 9.5:
                        g = terrain.height(x, y)
                        fences.append((x, y, g + (h - 0.3) / 2, 2.0, 0.03, (h + 0.3) / 2, th,
                                       albedo))
            s += run
    if st.kerbs:
        rng = np.random.default_rng([seed, 24, side_i])
        off = rng.uniform(9.6, 10.0)
        albedo = rng.uniform(0.2, 0.4)
        for s0 in np.arange(s_lo, s_hi - 4.0, 4.0):
            x, y, th = road.at(s0 + 2.0, side * off)
            if road.clearance(_box_footprint(x, y, th, 2.0, 0.15)).min() > off - 0.6:
                g = terrain.height(x, y)
                kerbs.append((x, y, g - 0.075, 2.0, 0.15, 0.225, th, albedo))


class _LaneWander:
    """Ego lateral offset along the road: the lane centre plus a slow sinusoidal wander."""

    def __init__(self, rng: np.random.Generator):
        self.amp, self.lam = rng.uniform(0.05, 0.25), rng.uniform(40.0, 120.0)
        self.phase = rng.uniform(0.0, 2 * math.pi)

    def offset(self, s):
        return _EGO_LANE + self.amp * np.sin(2 * math.pi * np.asarray(s) / self.lam + self.phase)

    def slope(self, s):
        """d offset / d s."""
        w = 2 * math.pi / self.lam
        return self.amp * w * np.cos(w * np.asarray(s) + self.phase)


def _drive(rng: np.random.Generator, road: _Road, lane: _LaneWander, cfg: SimConfig
           ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Ego arc length, speed and acceleration at the frame times -> three (N,) arrays.

    The speed is the ego's own speed along its path (in its lane, off the centre line).
    """
    steps = max(1, int(round(1.0 / (cfg.rate_hz * _SIM_DT))))
    dt = 1.0 / (cfg.rate_hz * steps)
    abs_k = np.abs(road.kappa)
    vmin, vmax = cfg.speed_min, cfg.speed_max

    def new_target(allow_stop: bool = True) -> float:
        stop = rng.random() < cfg.stop_prob
        cruise = float(np.clip(rng.normal(cfg.speed_typical, 2.5), vmin, vmax))
        return vmin if stop and allow_stop else cruise

    target = new_target(allow_stop=False)          # sequences start on the move
    v, s, t, t_next = target, 0.0, 0.0, rng.uniform(4.0, 12.0)
    S, V, A = np.empty(cfg.frames), np.empty(cfg.frames), np.empty(cfg.frames)
    a = 0.0
    for i in range(cfg.frames):
        S[i], V[i], A[i] = s, v, a
        for _ in range(steps):
            if t >= t_next:
                target = new_target()
                t_next = t + (rng.uniform(2.0, 5.0) if target == vmin else rng.uniform(4.0, 12.0))
            i0 = min(int((s - road.s_min) / _ROAD_DS), len(abs_k) - 1)
            k_ahead = abs_k[i0: i0 + int((2.5 * v + 10.0) / _ROAD_DS) + 1].max(initial=0.0)
            v_curve = math.sqrt(cfg.max_lateral_accel / k_ahead) if k_ahead > 1e-9 else math.inf
            goal = min(max(min(target, v_curve), vmin), vmax)
            dv = min(max(goal - v, -cfg.max_decel * dt), cfg.max_accel * dt)
            a = dv / dt
            v = min(max(v + dv, vmin), vmax)
            # centre-line rate for the ego to travel at v on its offset path
            off, dof = float(lane.offset(s)), float(lane.slope(s))
            s += v * dt / math.hypot(1.0 - road.kappa[i0] * off, dof)
            t += dt
    return S, V, A


# ------------------------------------------------------------------------------------------------
# Ray casting
# ------------------------------------------------------------------------------------------------


def _wrap(a: np.ndarray) -> np.ndarray:
    return (a + np.pi) % (2 * np.pi) - np.pi


class Simulator:
    """Procedural street + spinning LiDAR for one sequence.

    Attributes:
        config: the SimConfig used: the one given, with ``randomize``'s draws in place.
        requested_config: the SimConfig given.
        style: the SceneStyle of the layout.
        elevations: (H,) beam elevations, radians, row 0 at the top.
        azimuths: (W,) column azimuths, radians, in (-pi, pi).
        times: (N,) scan timestamps, seconds (frame i at i / rate_hz).
        world_poses: (N, 4, 4) sensor -> world.
        poses_lidar: (N, 4, 4) sensor-i -> sensor-0 (identity at frame 0), float64.
        speeds: (N,) ego speed at each frame, m/s.
        Tr: (4, 4) velodyne -> camera calibration written to calib.txt.
    """

    def __init__(self, config: SimConfig = SimConfig()):
        self.requested_config = config
        self.style, overrides = _draw_style(config)
        cfg = self.config = replace(config, **overrides) if overrides else config
        sensor = cfg.sensor
        self.H, self.W = sensor.height, sensor.width
        self.elevations = beam_elevations(sensor, cfg.beam_profile)
        self._el_asc = self.elevations[::-1].copy()
        self._daz = 2 * math.pi / self.W
        self._az0 = -math.pi + self._daz / 2
        self.azimuths = self._az0 + self._daz * np.arange(self.W)
        ce, se = np.cos(self.elevations), np.sin(self.elevations)
        ca, sa = np.cos(self.azimuths), np.sin(self.azimuths)
        #: (H * W, 3) unit ray directions in the sensor frame, ray index = row * W + column.
        self.directions = np.stack([np.outer(ce, ca), np.outer(ce, sa),
                                    np.repeat(se[:, None], self.W, 1)], -1).reshape(-1, 3)
        self._max_abs_el = float(np.abs(self.elevations).max())
        self.Tr = default_calibration()
        self.times = np.arange(cfg.frames, dtype=np.float64) / cfg.rate_hz

        seed = int(cfg.seed)
        st = self.style
        self.terrain = _Terrain(np.random.default_rng([seed, 1]), cfg.terrain_amplitude,
                                st.terrain_wavelength)
        duration = cfg.frames / cfg.rate_hz
        # Road (and scene) far enough ahead that nothing beyond its end can come into view:
        # the ego's reach (on curves the centre line runs up to ~7 % faster than the ego in its
        # lane) plus the oncoming traffic's travel plus a margin beyond max_range.
        reach = duration * (1.1 * cfg.speed_max + _TRAFFIC_SPEED[1])
        self.road = _Road(np.random.default_rng([seed, 2]),
                          reach + max(_ROAD_POST, cfg.max_range + 100.0), st)
        self._lane = _LaneWander(np.random.default_rng([seed, 11]))
        S, self.speeds, accel = _drive(np.random.default_rng([seed, 3]), self.road, self._lane, cfg)
        scene = _build_scene(seed, self.road, self.terrain, cfg, st)
        self._boxes, self._cyl, self._ell, self._traffic = scene
        self._index = (_Index(self._boxes.center[:, :2], np.hypot(self._boxes.half[:, 0],
                                                                  self._boxes.half[:, 1])),
                       _Index(self._cyl.xy, self._cyl.radius),
                       _Index(self._ell.center[:, :2], self._ell.radii[:, 0]))
        self.world_poses = self._ego_poses(np.random.default_rng([seed, 9]), S, accel)
        self.poses_lidar = invert_transform(self.world_poses[0]) @ self.world_poses
        self.poses_lidar[0] = np.eye(4)

    # -------------------------------------------------------------------------------- trajectory
    def _ego_poses(self, rng: np.random.Generator, S: np.ndarray, accel: np.ndarray) -> np.ndarray:
        cfg = self.config
        off, doff = self._lane.offset(S), self._lane.slope(S)
        x, y, th = self.road.at(S, off)
        k = np.interp(S, self.road.s, self.road.kappa)
        yaw = th + np.arctan2(doff, 1.0 - k * off)
        g, gx, gy = self.terrain.height_grad(x, y)
        slope_f = gx * np.cos(yaw) + gy * np.sin(yaw)
        slope_l = -gx * np.sin(yaw) + gy * np.cos(yaw)
        t = self.times
        f = rng.uniform(0.3, 1.5, 4)
        p = rng.uniform(0, 2 * math.pi, 4)
        wave = np.sin(2 * math.pi * f[:, None] * t[None] + p[:, None])        # (4, N)
        bounce_p = math.radians(0.15) * (wave[0] + 0.5 * wave[1])           # suspension
        bounce_r = math.radians(0.12) * (wave[2] + 0.5 * wave[3])
        pitch = -np.arctan(slope_f) - 0.003 * accel + bounce_p   # nose dips when braking
        roll = np.arctan(slope_l) + bounce_r
        T = np.empty((cfg.frames, 4, 4))
        for i in range(cfg.frames):
            T[i] = make_transform(euler_to_matrix(roll[i], pitch[i], yaw[i]),
                                  [x[i], y[i], g[i] + cfg.mount_height])
        mounted = cfg.mount_roll_deg != 0 or cfg.mount_pitch_deg != 0
        if mounted:       # the sensor sits tilted on the vehicle (about its own origin)
            M = euler_to_matrix(math.radians(cfg.mount_roll_deg),
                                math.radians(cfg.mount_pitch_deg), 0.0)
            T[:, :3, :3] = T[:, :3, :3] @ M
        self._yaw, self._tilt = yaw, np.empty(cfg.frames)
        for i in range(cfg.frames):
            # the rotation left after the yaw bounds how far any ray moves off its window
            Rl = (euler_to_matrix(0.0, 0.0, yaw[i]).T @ T[i, :3, :3] if mounted
                  else euler_to_matrix(roll[i], pitch[i], 0.0))
            self._tilt[i] = math.acos(min(1.0, max(-1.0, (np.trace(Rl) - 1) / 2)))
        return T

    def __len__(self) -> int:
        return self.config.frames

    @property
    def static_boxes(self) -> Boxes:
        """World boxes of the buildings and parked cars (the static box obstacles)."""
        return self._boxes

    def moving_cars(self, i: int) -> Boxes:
        """World boxes of the moving cars at frame i's time (cars off the road's ends are gone)."""
        tr, t = self._traffic, self.times[self._check_index(i)]
        s = tr.s0 + tr.speed * t
        keep = (s > self.road.s_min + 3) & (s < self.road.s_max - 3)
        s, off = s[keep], tr.offset[keep]
        x, y, th = self.road.at(s, off)
        yaw = np.where(tr.speed[keep] < 0, th + math.pi, th)
        g = self.terrain.height(x, y)
        half = tr.half[keep].copy()
        bottom, top = g - 0.2, g + 2 * half[:, 2]
        half[:, 2] = (top - bottom) / 2
        center = np.stack([x, y, (top + bottom) / 2], 1)
        return Boxes(center, half, _wrap(yaw), np.full(len(s), MOVING_CAR, np.int8),
                     tr.albedo[keep], ident=np.nonzero(keep)[0])

    def _check_index(self, i: int) -> int:
        if not isinstance(i, (int, np.integer)) or not -len(self) <= i < len(self):
            raise IndexError(f"frame {i!r} out of range for {len(self)} frames")
        return int(i) % len(self)

    # -------------------------------------------------------------------------------- culling
    def _windows(self, az_c, half_w, full, d_min, d_max, z_lo, z_hi, o, tilt, yaw):
        """Per object (K,) conservative ray windows -> (c_lo, n_c, r_lo, n_r) int arrays.

        az_c/half_w: world azimuth interval centre and half width of the horizontal footprint
        as seen from the sensor; full: footprint contains the sensor; d_min/d_max: horizontal
        distance range to the footprint; z_lo/z_hi: vertical extent.
        """
        dz_hi, dz_lo = z_hi - o[2], z_lo - o[2]
        el_hi = np.arctan2(dz_hi, np.where(dz_hi > 0, d_min, d_max)) + tilt
        el_lo = np.arctan2(dz_lo, np.where(dz_lo < 0, d_min, d_max)) - tilt
        E = min(self._max_abs_el + tilt, math.radians(89.0))
        m_az = 2 * math.asin(min(1.0, math.sin(tilt / 2) / math.cos(E))) + 1e-9
        a_lo = _wrap(az_c - yaw) - half_w - m_az
        a_hi = a_lo + 2 * half_w + 2 * m_az
        c_lo = np.ceil((a_lo - self._az0) / self._daz).astype(np.int64)
        c_hi = np.floor((a_hi - self._az0) / self._daz).astype(np.int64)
        n_c = np.clip(c_hi - c_lo + 1, 0, self.W)
        all_c = full | (a_hi - a_lo >= 2 * math.pi)
        c_lo = np.where(all_c, 0, c_lo)
        n_c = np.where(all_c, self.W, n_c)
        i_lo = np.searchsorted(self._el_asc, el_lo, "left")
        i_hi = np.searchsorted(self._el_asc, el_hi, "right")
        n_r = np.maximum(i_hi - i_lo, 0)
        r_lo = self.H - i_hi
        return c_lo, n_c, r_lo, n_r

    def _pairs(self, c_lo, n_c, r_lo, n_r) -> Tuple[np.ndarray, np.ndarray]:
        """Expand windows to candidate (object index (P,), ray index (P,)) pairs."""
        n = (n_c * n_r).astype(np.int64)
        total = int(n.sum())
        if total == 0:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        obj = np.repeat(np.arange(len(n)), n)
        start = np.cumsum(n) - n
        j = np.arange(total, dtype=np.int64) - start[obj]
        nr = n_r[obj]
        col = (c_lo[obj] + j // nr) % self.W
        row = r_lo[obj] + j % nr
        return obj, row * self.W + col

    # -------------------------------------------------------------------------------- primitives
    def _cast_boxes(self, bx: Boxes, o, D, tilt, yaw):
        q = bx.center[:, :2] - o[:2]
        c, s = np.cos(bx.yaw), np.sin(bx.yaw)
        # footprint corners relative to the sensor
        u = np.array([-1, 1, 1, -1], float)
        v = np.array([-1, -1, 1, 1], float)
        hx, hy = bx.half[:, :1], bx.half[:, 1:2]
        cx = q[:, :1] + c[:, None] * u * hx - s[:, None] * v * hy
        cy = q[:, 1:2] + s[:, None] * u * hx + c[:, None] * v * hy
        az_c = np.arctan2(q[:, 1], q[:, 0])
        dl = _wrap(np.arctan2(cy, cx) - az_c[:, None])
        # local sensor position
        olx = -(c * q[:, 0] + s * q[:, 1])
        oly = -(-s * q[:, 0] + c * q[:, 1])
        olz = o[2] - bx.center[:, 2]
        ex = np.maximum(np.abs(olx) - bx.half[:, 0], 0.0)
        ey = np.maximum(np.abs(oly) - bx.half[:, 1], 0.0)
        d_min = np.hypot(ex, ey)
        d_max = np.sqrt(cx ** 2 + cy ** 2).max(1)
        keep = d_min < self.config.max_range
        full = (ex == 0) & (ey == 0)
        mid = 0.5 * (dl.max(1) + dl.min(1))
        half_w = 0.5 * (dl.max(1) - dl.min(1))
        win = self._windows(az_c + mid, half_w, full, d_min, d_max,
                            bx.center[:, 2] - bx.half[:, 2], bx.center[:, 2] + bx.half[:, 2],
                            o, tilt, yaw)
        win = tuple(np.where(keep, w, 0) for w in win)
        obj, ray = self._pairs(*win)
        d = D[ray]
        co, so = c[obj], s[obj]
        dx = co * d[:, 0] + so * d[:, 1]
        dy = -so * d[:, 0] + co * d[:, 1]
        dz = d[:, 2]
        tn = np.full(len(obj), -np.inf)
        tf = np.full(len(obj), np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for dd, oo, hh in ((dx, olx[obj], bx.half[obj, 0]), (dy, oly[obj], bx.half[obj, 1]),
                               (dz, olz[obj], bx.half[obj, 2])):
                inv = 1.0 / np.where(np.abs(dd) < 1e-12, 1e-12, dd)
                t1 = (-hh - oo) * inv
                t2 = (hh - oo) * inv
                tn = np.maximum(tn, np.minimum(t1, t2))
                tf = np.minimum(tf, np.maximum(t1, t2))
        hit = (tn <= tf) & (tn > 0)
        return obj[hit], ray[hit], tn[hit]

    def _cast_cylinders(self, cy_: _Cylinders, o, D, tilt, yaw):
        q = cy_.xy - o[:2]
        dist = np.hypot(q[:, 0], q[:, 1])
        r = cy_.radius
        keep = dist - r < self.config.max_range
        full = dist <= r
        half_w = np.arcsin(np.clip(r / np.maximum(dist, 1e-9), 0.0, 1.0))
        win = self._windows(np.arctan2(q[:, 1], q[:, 0]), half_w, full, np.maximum(dist - r, 0.0),
                            dist + r, cy_.z0, cy_.z1, o, tilt, yaw)
        win = tuple(np.where(keep, w, 0) for w in win)
        obj, ray = self._pairs(*win)
        d = D[ray]
        ox, oy = -q[obj, 0], -q[obj, 1]
        a = d[:, 0] ** 2 + d[:, 1] ** 2
        b = 2 * (ox * d[:, 0] + oy * d[:, 1])
        c = ox ** 2 + oy ** 2 - r[obj] ** 2
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore", divide="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        z = o[2] + t * d[:, 2]
        hit = (disc > 0) & (a > 1e-12) & (t > 0) & (z >= cy_.z0[obj]) & (z <= cy_.z1[obj])
        return obj[hit], ray[hit], t[hit]

    def _cast_ellipsoids(self, el: _Ellipsoids, o, D, tilt, yaw):
        q = el.center[:, :2] - o[:2]
        dist = np.hypot(q[:, 0], q[:, 1])
        rh = el.radii[:, 0]
        keep = dist - rh < self.config.max_range
        full = dist <= rh
        half_w = np.arcsin(np.clip(rh / np.maximum(dist, 1e-9), 0.0, 1.0))
        win = self._windows(np.arctan2(q[:, 1], q[:, 0]), half_w, full, np.maximum(dist - rh, 0.0),
                            dist + rh, el.center[:, 2] - el.radii[:, 2],
                            el.center[:, 2] + el.radii[:, 2],
                            o, tilt, yaw)
        win = tuple(np.where(keep, w, 0) for w in win)
        obj, ray = self._pairs(*win)
        inv_r = 1.0 / el.radii[obj]
        d = D[ray] * inv_r
        oc = (o - el.center[obj]) * inv_r
        a = (d * d).sum(1)
        b = 2 * (oc * d).sum(1)
        c = (oc * oc).sum(1) - 1.0
        disc = b * b - 4 * a * c
        with np.errstate(invalid="ignore"):
            t = (-b - np.sqrt(disc)) / (2 * a)
        hit = (disc > 0) & (t > 0)
        return obj[hit], ray[hit], t[hit]

    # -------------------------------------------------------------------------------- scans
    def scan_with_labels(self, i: int) -> Tuple[np.ndarray, np.ndarray]:
        """Scan i in its sensor frame -> points (M, 4) float32 (x, y, z, intensity), labels (M,).

        Labels (int8) index SURFACE_CLASSES. Points come in ray order (row-major, row 0 = top beam).
        """
        i = self._check_index(i)
        cfg = self.config
        T = self.world_poses[i]
        o, R = T[:3, 3], T[:3, :3]
        D = self.directions @ R.T                       # (HW, 3) world directions
        tilt = float(self._tilt[i])
        yaw = float(self._yaw[i])
        near = [ix.near(o, cfg.max_range) for ix in self._index]
        boxes = _concat_boxes([_take(self._boxes, near[0]), self.moving_cars(i)])
        cyl, ell = _take(self._cyl, near[1]), _take(self._ell, near[2])
        results = (self._cast_boxes(boxes, o, D, tilt, yaw),
                   self._cast_cylinders(cyl, o, D, tilt, yaw),
                   self._cast_ellipsoids(ell, o, D, tilt, yaw))
        if self.style.porosity > 0:
            results = self._porous(results, boxes, near, len(D), i)
        n_rays = len(D)
        best = np.full(n_rays, np.inf)
        for obj, ray, t in results:
            np.minimum.at(best, ray, t)
        w_kind = np.full(n_rays, -1, np.int8)
        w_obj = np.zeros(n_rays, np.int64)
        for k, (obj, ray, t) in enumerate(results):
            win = t <= best[ray]
            w_kind[ray[win]] = k
            w_obj[ray[win]] = obj[win]
        t_ground = self.terrain.intersect(o, D, cfg.max_range)
        ground = t_ground <= best
        best = np.where(ground, t_ground, best)
        w_kind[ground] = 3
        valid = np.nonzero(best <= cfg.max_range)[0]

        rng = np.random.default_rng([int(cfg.seed), 10, i])
        keep = rng.random(len(valid)) >= cfg.dropout
        if cfg.beam_dropout > 0:
            # whole lasers that return nothing in this scan (a stream of its own: the other
            # draws, and so every scan without beam dropout, stay as they were)
            dead = np.random.default_rng([int(cfg.seed), 11, i]).random(self.H) < cfg.beam_dropout
            keep &= ~dead[valid // self.W]
        valid = valid[keep]
        t = best[valid]
        kind, obj = w_kind[valid], w_obj[valid]
        d = D[valid]
        p = o + t[:, None] * d                          # world hit points
        normal = np.zeros_like(p)
        lost = np.zeros(len(valid), bool)          # returns that never come back
        label = np.zeros(len(valid), np.int8)
        albedo = np.zeros(len(valid))
        sel = kind == 0
        if sel.any():
            ob = obj[sel]
            q = p[sel] - boxes.center[ob]
            c, s = np.cos(boxes.yaw[ob]), np.sin(boxes.yaw[ob])
            ql = np.stack([c * q[:, 0] + s * q[:, 1], -s * q[:, 0] + c * q[:, 1], q[:, 2]], 1)
            ax = np.argmax(np.abs(ql) / boxes.half[ob], 1)
            nl = np.zeros_like(ql)
            nl[np.arange(len(ax)), ax] = np.sign(ql[np.arange(len(ax)), ax])
            normal[sel] = np.stack([c * nl[:, 0] - s * nl[:, 1], s * nl[:, 0] + c * nl[:, 1],
                                    nl[:, 2]], 1)
            label[sel], albedo[sel] = boxes.label[ob], boxes.albedo[ob]
            if boxes.glass is not None:
                # window panes in a floor grid of the facades (not the roof) return nothing
                along = np.where(ax == 0, ql[:, 1], ql[:, 0])
                up = ql[:, 2] + boxes.half[ob, 2]
                pane = (boxes.glass[ob] & (ax != 2) & (np.mod(along, 2.8) < 1.5)
                        & (np.mod(up, 3.3) > 1.3) & (np.mod(up, 3.3) < 2.7))
                lost[np.nonzero(sel)[0][pane]] = True
        sel = kind == 1
        if sel.any():
            ob = obj[sel]
            normal[sel, :2] = (p[sel, :2] - cyl.xy[ob]) / cyl.radius[ob, None]
            label[sel], albedo[sel] = cyl.label[ob], cyl.albedo[ob]
        sel = kind == 2
        if sel.any():
            ob = obj[sel]
            normal[sel] = (p[sel] - ell.center[ob]) / ell.radii[ob] ** 2
            label[sel], albedo[sel] = ell.label[ob], ell.albedo[ob]
        sel = kind == 3
        if sel.any():
            _, gx, gy = self.terrain.height_grad(p[sel, 0], p[sel, 1])
            normal[sel] = np.stack([-gx, -gy, np.ones_like(gx)], 1)
            label[sel] = GROUND
            albedo[sel] = 0.22 + 0.06 * np.sin(0.7 * p[sel, 0]) * np.sin(0.9 * p[sel, 1])
        normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
        cos_inc = np.abs((normal * d).sum(1))

        r = t + rng.normal(0.0, cfg.noise_std, len(t)) if cfg.noise_std > 0 else t
        ok = (r > 0.1) & (r <= cfg.max_range)
        signal = albedo * (0.35 + 0.65 * cos_inc)
        if cfg.intensity_range_m > 0:
            signal = signal / (1.0 + (t / cfg.intensity_range_m) ** 2)
        intensity = signal + rng.normal(0.0, 0.02, len(t))
        intensity = np.clip(intensity, 0.0, 1.0)
        if cfg.min_intensity > 0:
            # weak returns drop out, the weaker the likelier
            weak = np.random.default_rng([int(cfg.seed), 13, i]).random(len(t))
            lost |= weak < 1.0 - signal / cfg.min_intensity
        ok &= ~lost
        pts = np.empty((int(ok.sum()), 4), np.float32)
        pts[:, :3] = self.directions[valid[ok]] * r[ok, None]
        pts[:, 3] = intensity[ok]
        return pts, label[ok]

    def _porous(self, results, boxes: Boxes, near, n_rays: int, i: int):
        """Foliage and fences let a share ``style.porosity`` of their rays through; a ray that
        stops in foliage does so a little inside it (exponential, mean 0.2 m, at most 1 m).

        results: ((obj, ray, t), ...) of boxes, cylinders, ellipsoids -> the same, thinned.
        Whether a ray passes an object depends on the ray's draw and the object's index in the
        whole scene only, so culling (which candidates are tested) cannot change a scan.
        """
        rng = np.random.default_rng([int(self.config.seed), 12, i])
        u, depth = rng.random(n_rays), np.minimum(rng.exponential(0.2, n_rays), 1.0)
        phi = 0.6180339887498949                     # golden-ratio offsets between objects

        def passes(ray, scene_index):
            return (u[ray] + phi * scene_index) % 1.0 < self.style.porosity

        (bo, br, bt), cyl, (eo, er, et) = results
        static = bo < len(near[0])
        gid = np.zeros(len(bo), np.int64)
        gid[static] = near[0][bo[static]]
        keep_b = ~(static & (boxes.label[bo] == FENCE) & passes(br, gid))
        keep_e = ~passes(er, near[2][eo])
        et = et + depth[er]
        return ((bo[keep_b], br[keep_b], bt[keep_b]), cyl,
                (eo[keep_e], er[keep_e], et[keep_e]))

    def scan(self, i: int) -> np.ndarray:
        """Scan i -> (M, 4) float32 (x, y, z, intensity) in the sensor frame at world_poses[i]."""
        return self.scan_with_labels(i)[0]

    def scan_with_times(self, i: int, rolling_shutter: bool = True, stamp: str = "start"
                        ) -> Tuple[np.ndarray, np.ndarray]:
        """Scan i as a spinning sensor moving during its sweep measures it.

        The sweep turns through 360 degrees in 1 / rate_hz seconds from azimuth -pi (behind
        the sensor); each point's time is its azimuth's. ``stamp`` says where the frame's
        stamp lies: at the sweep's start ("start", as Ouster drivers stamp; the sweep runs
        towards frame i + 1, times in [0, T)) or at its end ("end", as the Velodyne driver
        stamps its last packet; the sweep comes from frame i - 1, times in [-T, 0)). With
        ``rolling_shutter`` the points are where a sensor moving at that sweep's constant
        twist sees them, so only deskewing recovers the scan of ``scan(i)``; the ground truth
        stays the pose at the stamp.

        Returns:
            (M, 4) float32 (x, y, z, intensity) and (M,) float64 seconds from the stamp.
        """
        from ..odometry.deskew import motion_compensate

        if stamp not in ("start", "end"):
            raise ValueError(f"stamp must be 'start' or 'end', got {stamp!r}")
        i = self._check_index(i)
        pts = self.scan(i)
        period = 1.0 / self.config.rate_hz
        az = np.arctan2(pts[:, 1], pts[:, 0]).astype(np.float64)
        times = (az + math.pi) / (2 * math.pi) * period
        if stamp == "end":
            times = times - period
        if rolling_shutter and len(self) > 1:
            out = pts.copy()
            out[:, :3] = motion_compensate(pts[:, :3], -times, self.sweep_twist(i, stamp))
            pts = out
        return pts, times

    def sweep_twist(self, i: int, stamp: str = "start") -> np.ndarray:
        """(6,) constant body twist (v m/s, w rad/s) of scan i's sweep in ``scan_with_times``:
        the motion towards frame i + 1 for start-stamped sweeps, from frame i - 1 for
        end-stamped ones (the neighbour on the other side at the ends of the sequence)."""
        from ..geometry import se3_log

        if stamp not in ("start", "end"):
            raise ValueError(f"stamp must be 'start' or 'end', got {stamp!r}")
        i = self._check_index(i)
        if stamp == "end":
            j, k = (i - 1, i) if i >= 1 else (i, i + 1)
        else:
            j, k = (i, i + 1) if i + 1 < len(self) else (i - 1, i)
        period = 1.0 / self.config.rate_hz
        return se3_log(invert_transform(self.poses_lidar[j]) @ self.poses_lidar[k]) / period

    def pair_gt(self, i: int, j: int) -> np.ndarray:
        """(4, 4) transform mapping scan j's points into scan i's frame: P_i^-1 P_j."""
        i, j = self._check_index(i), self._check_index(j)
        return invert_transform(self.poses_lidar[i]) @ self.poses_lidar[j]


# ------------------------------------------------------------------------------------------------
# Writing a KITTI-layout sequence
# ------------------------------------------------------------------------------------------------


def simulate_sequence(out_root: str | os.PathLike, seq, config: SimConfig = SimConfig(),
                      progress: bool = True, overwrite: bool = False, *,
                      frames: Optional[range] = None, poses: bool = True,
                      sim: Optional["Simulator"] = None) -> Path:
    """Simulate ``config.frames`` scans and write them as KITTI sequence ``seq`` under out_root.

    ``frames`` writes only that part of the drive (a step-1 range; times and poses re-based
    at its first frame), ``poses=False`` writes no poses file (an unlabelled recording), and
    ``sim`` reuses a ``Simulator(config)`` already built (several parts of one drive).

    Writes ROOT/sequences/XX/{velodyne/NNNNNN.bin, calib.txt, times.txt, sim.json} and
    ROOT/poses/XX.txt (camera-frame poses ``Tr P_lidar Tr^-1``, identity at frame 0); sim.json
    records the settings used (randomised draws included) and the layout. Refuses (FileExistsError)
    to write into a sequence that already holds scans unless ``overwrite``, which first removes
    the old scans. Returns the sequence directory.
    """
    from tqdm import tqdm

    seq = normalize_seq(seq)
    root = Path(out_root)
    if root.exists() and not root.is_dir():
        raise NotADirectoryError(f"output root is not a directory: {root}")
    seq_dir = root / "sequences" / seq
    vel = seq_dir / "velodyne"
    old = sorted(vel.glob("*.bin")) if vel.is_dir() else []
    if old and not overwrite:
        raise FileExistsError(f"{vel} already holds {len(old)} scans "
                              "(overwrite=True / --overwrite replaces them)")
    sim = Simulator(config) if sim is None else sim
    frames = range(len(sim)) if frames is None else frames
    if frames.step != 1 or not 0 <= frames.start < frames.stop <= len(sim):
        raise ValueError(f"frames {frames} is not a step-1 part of the {len(sim)} frames")
    vel.mkdir(parents=True, exist_ok=True)
    for p in old:
        p.unlink()
    write_calib(seq_dir / "calib.txt", sim.Tr)
    record = {"config": asdict(sim.config), "requested": asdict(sim.requested_config),
              "layout": sim.style.layout}
    (seq_dir / "sim.json").write_text(json.dumps(record, indent=1) + "\n")
    times, poses_lidar = sim.times[frames.start:frames.stop], sim.poses_lidar[frames.start:frames.stop]
    if frames.start:                                  # re-based at the part's first frame
        times = times - times[0]
        poses_lidar = invert_transform(poses_lidar[0]) @ poses_lidar
    (seq_dir / "times.txt").write_text("".join(f"{t:.6e}\n" for t in times))
    pose_file = root / "poses" / f"{seq}.txt"
    if poses:
        poses_cam = lidar_to_cam_poses(poses_lidar, sim.Tr)
        poses_cam[0] = np.eye(4)                      # exactly, not to round-off
        write_poses(pose_file, poses_cam)
    elif pose_file.is_file():
        pose_file.unlink()                            # the old scans' poses would not match
    for k, i in enumerate(tqdm(frames, desc=f"simulate seq {seq}", unit="scan",
                               disable=not progress)):
        with atomic_write(vel / f"{k:06d}.bin") as tmp:
            write_scan(tmp, sim.scan(i))
    return seq_dir


def synthetic_scan(n: int, sensor, seed: int):
    """(n, 3) float32 points of a structured scene (ground + walls + clutter) for timing.

    Beams at the sensor's row elevations, azimuths uniform: the load on projection and network
    is what a real scan of n points gives.
    """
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
