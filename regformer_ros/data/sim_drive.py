"""The ego drive of the simulator: lane wander, speed profile and the sensor poses.

``drive_profile`` integrates the ego's speed along the road (``_SIM_DT`` steps): cruising targets
around ``speed_typical``, stops (``stop_prob``), acceleration and braking limits, and the
curve speed that ``max_lateral_accel`` allows on the road ahead. ``LaneWander`` is the ego's
lateral offset (its lane plus a slow sinusoidal wander). ``ego_poses`` turns arc lengths into
sensor poses: heading along the offset path, pitch and roll from the terrain slope, a nose dip
when braking, a suspension bounce, and the sensor's fixed mount tilt. Random streams: the
speed targets ``[seed, 3]``, the bounce ``[seed, 9]``, the lane wander ``[seed, 11]``.

Part of ``data/simulate.py`` (which re-exports the public names).
"""
from __future__ import annotations

import math
from typing import Tuple

import numpy as np

from ..geometry import euler_to_matrix, make_transform
from .sim_config import SimConfig
from .sim_scene import ROAD_DS, Road, Terrain


_EGO_LANE = -1.75        # ego lane: lateral offset from the road centre line (left positive), m
_SIM_DT = 0.02           # speed integration step, seconds


class LaneWander:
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


def drive_profile(rng: np.random.Generator, road: Road, lane: LaneWander, cfg: SimConfig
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
            i0 = min(int((s - road.s_min) / ROAD_DS), len(abs_k) - 1)
            k_ahead = abs_k[i0: i0 + int((2.5 * v + 10.0) / ROAD_DS) + 1].max(initial=0.0)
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


def ego_poses(rng: np.random.Generator, S: np.ndarray, accel: np.ndarray, road: Road,
               lane: LaneWander, terrain: Terrain, times: np.ndarray, cfg: SimConfig
               ) -> Tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Sensor poses at arc lengths S (N,) -> world poses (N, 4, 4), yaw (N,), tilt (N,).

    tilt: the angle of the rotation left after the yaw, which bounds how far any ray moves
    off its culling window (``sim_sensor``).
    """
    off, doff = lane.offset(S), lane.slope(S)
    x, y, th = road.at(S, off)
    k = np.interp(S, road.s, road.kappa)
    yaw = th + np.arctan2(doff, 1.0 - k * off)
    g, gx, gy = terrain.height_grad(x, y)
    slope_f = gx * np.cos(yaw) + gy * np.sin(yaw)
    slope_l = -gx * np.sin(yaw) + gy * np.cos(yaw)
    f = rng.uniform(0.3, 1.5, 4)
    p = rng.uniform(0, 2 * math.pi, 4)
    wave = np.sin(2 * math.pi * f[:, None] * times[None] + p[:, None])    # (4, N)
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
    tilt = np.empty(cfg.frames)
    for i in range(cfg.frames):
        # the rotation left after the yaw bounds how far any ray moves off its window
        Rl = (euler_to_matrix(0.0, 0.0, yaw[i]).T @ T[i, :3, :3] if mounted
              else euler_to_matrix(roll[i], pitch[i], 0.0))
        tilt[i] = math.acos(min(1.0, max(-1.0, (np.trace(Rl) - 1) / 2)))
    return T, yaw, tilt
