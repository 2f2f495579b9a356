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

Where each part lives (a tree: each module imports only those listed above it; every public
name is importable from here):
    sim_config   the leaf: ``SimConfig``, the layouts' names ``SCENES``, ``beam_elevations``
                 (the beam table of the configured sensor).
    sim_scene    scene kinds: the surface classes (``SURFACE_CLASSES``, ``GROUND``..``KERB``,
                 ``STATIC_LABELS``), the layouts (``SceneStyle``, ``LAYOUTS``), ``Terrain``,
                 ``Road``, the object tables (``Boxes``, ``Cylinders``, ``Ellipsoids``,
                 ``Traffic``), ``build_scene`` along the road and its clutter.
    sim_sensor   the sensor model: ``SpinningLidar`` (the base of ``Simulator``: ``scan``,
                 ``scan_with_labels``, ``scan_with_times``, ``sweep_twist``), i.e. culling,
                 ray casting and the return model.
    sim_drive    the drive: ``LaneWander``, the speed profile (``drive_profile``), the sensor
                 poses along it (``ego_poses``).
    sim_random   the layout choice and the domain randomisation of ``SimConfig.randomize``
                 (``draw_style``).
    simulate     ``Simulator`` (builds the world and the drive of one sequence),
                 ``simulate_sequence`` (a KITTI-layout sequence on disk),
                 ``default_calibration``, ``normalize_seq``, ``synthetic_scan``.

Frames (all right-handed, metres):
    world   z up; the road starts near the origin.
    sensor  the LiDAR frame of REP-103 (x forward, y left, z up).
``Simulator.world_poses[i]`` maps sensor-i points into the world; ``Simulator.poses_lidar[i]``
is the same relative to frame 0 (identity at frame 0), the KITTI LiDAR-frame ground truth, so
``poses_lidar[i]^-1 @ poses_lidar[j]`` maps points of scan j into scan i's frame.

Determinism: everything is a function of ``SimConfig`` (seed included). ``scan(i)`` draws its
noise from a generator seeded by ``(seed, i)``, so scans can be generated in any order. A longer
sequence of the same seed starts with the same drive (poses identical) and, save for objects
near a place where the longer road crosses itself, the same scans. Random streams
(``np.random.default_rng([seed, k, ...])``, k): terrain 1, road 2, scene objects 4-8, glass and
clutter 21-24 (sim_scene); speed targets 3, bounce 9, lane wander 11 (sim_drive); per scan i:
noise and dropouts [10, i], dead beams [11, i], porosity [12, i], weak returns [13, i]
(sim_sensor); layout and randomisation 20 (sim_random).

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
from dataclasses import asdict, replace
from pathlib import Path
from typing import Optional

import numpy as np

from ..fileio import atomic_write
from ..geometry import euler_to_matrix, invert_transform, make_transform
from .kitti import lidar_to_cam_poses, write_calib, write_poses, write_scan
from .sim_config import SCENES, SimConfig, beam_elevations
from .sim_drive import LaneWander, drive_profile, ego_poses
from .sim_random import draw_style
from .sim_scene import (BUILDING, BUSH, CROWN, FENCE, GROUND, KERB, MOVING_CAR, PARKED_CAR, POLE,
                        ROAD_POST, STATIC_LABELS, SURFACE_CLASSES, TRAFFIC_SPEED, TRUNK, Boxes,
                        Range, Road, SceneStyle, SpatialIndex, Terrain, build_scene,
                        traffic_boxes)
from .sim_sensor import SpinningLidar

# The public names, as before the split into sim_config / sim_scene / sim_sensor / sim_drive /
# sim_random (issue 24): those of the other modules are re-exported from here.
__all__ = [
    "SimConfig", "Simulator", "simulate_sequence", "synthetic_scan", "default_calibration",
    "normalize_seq", "beam_elevations", "SceneStyle", "Range", "Boxes", "SCENES",
    "SURFACE_CLASSES", "STATIC_LABELS", "GROUND", "BUILDING", "POLE", "TRUNK", "CROWN",
    "PARKED_CAR", "MOVING_CAR", "BUSH", "FENCE", "KERB",
]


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


# ------------------------------------------------------------------------------------------------
# The simulator: the world and the drive of one sequence (its sensor: sim_sensor)
# ------------------------------------------------------------------------------------------------


class Simulator(SpinningLidar):
    """Procedural street + spinning LiDAR for one sequence.

    This class builds the world of the sequence (layout, terrain, road, scene, the drive and
    its poses); the sensor model (``scan``, ``scan_with_labels``, ``scan_with_times``,
    ``sweep_twist``, the culling and ray casting) is its base ``sim_sensor.SpinningLidar``.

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
        self.style, overrides = draw_style(config)
        cfg = self.config = replace(config, **overrides) if overrides else config
        self._init_beams(cfg.sensor, cfg.beam_profile)
        self.Tr = default_calibration()
        self.times = np.arange(cfg.frames, dtype=np.float64) / cfg.rate_hz

        seed = int(cfg.seed)
        st = self.style
        self.terrain = Terrain(np.random.default_rng([seed, 1]), cfg.terrain_amplitude,
                                st.terrain_wavelength)
        duration = cfg.frames / cfg.rate_hz
        # Road (and scene) far enough ahead that nothing beyond its end can come into view:
        # the ego's reach (on curves the centre line runs up to ~7 % faster than the ego in its
        # lane) plus the oncoming traffic's travel plus a margin beyond max_range.
        reach = duration * (1.1 * cfg.speed_max + TRAFFIC_SPEED[1])
        self.road = Road(np.random.default_rng([seed, 2]),
                          reach + max(ROAD_POST, cfg.max_range + 100.0), st)
        self._lane = LaneWander(np.random.default_rng([seed, 11]))
        S, self.speeds, accel = drive_profile(np.random.default_rng([seed, 3]), self.road, self._lane, cfg)
        scene = build_scene(seed, self.road, self.terrain, cfg, st)
        self._boxes, self._cyl, self._ell, self._traffic = scene
        self._index = (SpatialIndex(self._boxes.center[:, :2], np.hypot(self._boxes.half[:, 0],
                                                                  self._boxes.half[:, 1])),
                       SpatialIndex(self._cyl.xy, self._cyl.radius),
                       SpatialIndex(self._ell.center[:, :2], self._ell.radii[:, 0]))
        self.world_poses, self._yaw, self._tilt = ego_poses(
            np.random.default_rng([seed, 9]), S, accel, self.road, self._lane, self.terrain,
            self.times, cfg)
        self.poses_lidar = invert_transform(self.world_poses[0]) @ self.world_poses
        self.poses_lidar[0] = np.eye(4)

    def __len__(self) -> int:
        return self.config.frames

    @property
    def static_boxes(self) -> Boxes:
        """World boxes of the buildings and parked cars (the static box obstacles)."""
        return self._boxes

    def moving_cars(self, i: int) -> Boxes:
        """World boxes of the moving cars at frame i's time (cars off the road's ends are gone)."""
        return traffic_boxes(self._traffic, self.road, self.terrain,
                              self.times[self._check_index(i)])

    def _check_index(self, i: int) -> int:
        if not isinstance(i, (int, np.integer)) or not -len(self) <= i < len(self):
            raise IndexError(f"frame {i!r} out of range for {len(self)} frames")
        return int(i) % len(self)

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
