"""The simulator's sensor model: a spinning multi-beam LiDAR ray-cast against the scene.

The beams come from ``sim_config.beam_elevations`` (HDL-64E-like non-uniform elevations by
default, the real HDL-64E S2 table on request); the azimuth columns are uniform.
``SpinningLidar`` (the base of ``simulate.Simulator``) casts every ray of a scan with vectorised
numpy: a Newton solve against the terrain height field (``sim_scene.Terrain.intersect``), the
slab method for boxes, closed forms for vertical cylinders and ellipsoids. Each object is tested
only against the rays of its angular footprint (a conservative azimuth x elevation window,
widened by the sensor's tilt), and the nearest hit wins. Then the returns: random dropouts and
whole dead beams, glass panes and porous foliage and fences, surface normals, intensity (albedo,
incidence, range falloff), weak returns that come back empty, Gaussian range noise;
``scan_with_times`` adds each point's time in the sweep and the rolling shutter of a moving
sensor. Streams, per scan i: noise and dropouts ``[seed, 10, i]``, dead beams ``[seed, 11, i]``,
porosity ``[seed, 12, i]``, weak returns ``[seed, 13, i]``.

Part of ``data/simulate.py`` (which re-exports the public names).
"""
from __future__ import annotations

import math
from typing import Tuple, Union

import numpy as np

from ..geometry import invert_transform, motion_compensate, se3_log
from ..protocol import SensorConfig
from .sim_config import beam_elevations
from .sim_scene import (FENCE, GROUND, Boxes, Cylinders, Ellipsoids, concat_boxes, take_objects,
                        wrap_angle)

class SpinningLidar:
    """The sensor half of ``Simulator``: beams, ray casting and the return model.

    ``_init_beams`` sets the beam and column tables; the casts use them and
    ``config.max_range``. ``scan_with_labels`` and the rest read the world from the host
    (``Simulator``): ``config``, ``style``, ``terrain``, ``world_poses``, ``poses_lidar``,
    ``_tilt``/``_yaw`` (per frame), the static object tables ``_boxes``/``_cyl``/``_ell`` with
    their ``_index``, ``moving_cars(i)``, ``_check_index(i)`` and ``len()``.
    """

    def _init_beams(self, sensor: SensorConfig, profile: Union[float, str, None]) -> None:
        """Beam elevations, column azimuths and the (H * W, 3) sensor-frame ray directions."""
        self.H, self.W = sensor.height, sensor.width
        self.elevations = beam_elevations(sensor, profile)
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
        a_lo = wrap_angle(az_c - yaw) - half_w - m_az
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
        dl = wrap_angle(np.arctan2(cy, cx) - az_c[:, None])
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

    def _cast_cylinders(self, cy_: Cylinders, o, D, tilt, yaw):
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

    def _cast_ellipsoids(self, el: Ellipsoids, o, D, tilt, yaw):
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
        The steps: the nearest hit of every ray, the rays that return (dropouts, dead beams),
        the surface each hit lies on, then the returns (range noise, intensity, lost returns).
        """
        i = self._check_index(i)
        o, D, best, kind, obj, objects = self._nearest_hits(i)
        rng = np.random.default_rng([int(self.config.seed), 10, i])   # dropouts, then noise
        valid = self._returning_rays(i, best, rng)
        t, d = best[valid], D[valid]
        p = o + t[:, None] * d                          # world hit points
        normal, label, albedo, lost = self._surfaces(p, kind[valid], obj[valid], *objects)
        cos_inc = np.abs((normal * d).sum(1))
        pts, ok = self._returns(i, valid, t, cos_inc, albedo, lost, rng)
        return pts, label[ok]

    def _nearest_hits(self, i: int):
        """The nearest hit of every ray of scan i, over the objects within range and the ground.

        Returns:
            o: (3,) the sensor's origin in the world. D: (HW, 3) world ray directions.
            best: (HW,) range of the nearest hit (inf: none). kind: (HW,) int8 what it hit
            (0 box, 1 cylinder, 2 ellipsoid, 3 ground, -1 nothing). obj: (HW,) int64 which
            one, indexing ``objects``: (Boxes, Cylinders, Ellipsoids) within range, the moving
            cars of frame i among the boxes.
        """
        cfg = self.config
        T = self.world_poses[i]
        o, R = T[:3, 3], T[:3, :3]
        D = self.directions @ R.T                       # (HW, 3) world directions
        tilt = float(self._tilt[i])
        yaw = float(self._yaw[i])
        near = [ix.near(o, cfg.max_range) for ix in self._index]
        boxes = concat_boxes([take_objects(self._boxes, near[0]), self.moving_cars(i)])
        cyl, ell = take_objects(self._cyl, near[1]), take_objects(self._ell, near[2])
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
        return o, D, best, w_kind, w_obj, (boxes, cyl, ell)

    def _returning_rays(self, i: int, best: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Indices (K,) of scan i's rays that hit within range and are not dropped: random
        dropouts (``rng``, the scan's stream [seed, 10, i]) and whole dead lasers."""
        cfg = self.config
        valid = np.nonzero(best <= cfg.max_range)[0]
        keep = rng.random(len(valid)) >= cfg.dropout
        if cfg.beam_dropout > 0:
            # whole lasers that return nothing in this scan (a stream of its own: the other
            # draws, and so every scan without beam dropout, stay as they were)
            dead = np.random.default_rng([int(cfg.seed), 11, i]).random(self.H) < cfg.beam_dropout
            keep &= ~dead[valid // self.W]
        return valid[keep]

    def _surfaces(self, p: np.ndarray, kind: np.ndarray, obj: np.ndarray, boxes: Boxes,
                  cyl: Cylinders, ell: Ellipsoids):
        """The surface at each hit: p (K, 3) world hit points, kind / obj (K,) what was hit.

        Returns:
            normal (K, 3) unit world normals, label (K,) int8, albedo (K,), lost (K,) bool:
            hits on glass panes, which return nothing.
        """
        normal = np.zeros_like(p)
        lost = np.zeros(len(p), bool)
        label = np.zeros(len(p), np.int8)
        albedo = np.zeros(len(p))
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
        return normal, label, albedo, lost

    def _returns(self, i: int, valid: np.ndarray, t: np.ndarray, cos_inc: np.ndarray,
                 albedo: np.ndarray, lost: np.ndarray, rng: np.random.Generator):
        """What the sensor measures of K hits: valid (K,) ray indices, t (K,) true ranges,
        cos_inc (K,) incidence cosines, albedo (K,), lost (K,) returns that never come back;
        ``rng`` continues the scan's stream [seed, 10, i] (range then intensity noise).

        Returns:
            (M, 4) float32 sensor-frame points (x, y, z, intensity) and (K,) bool: which hits
            they are.
        """
        cfg = self.config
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
            lost = lost | (weak < 1.0 - signal / cfg.min_intensity)
        ok &= ~lost
        pts = np.empty((int(ok.sum()), 4), np.float32)
        pts[:, :3] = self.directions[valid[ok]] * r[ok, None]
        pts[:, 3] = intensity[ok]
        return pts, ok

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

    # -------------------------------------------------------------------------------- sweep timing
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
        if stamp not in ("start", "end"):
            raise ValueError(f"stamp must be 'start' or 'end', got {stamp!r}")
        i = self._check_index(i)
        if stamp == "end":
            j, k = (i - 1, i) if i >= 1 else (i, i + 1)
        else:
            j, k = (i, i + 1) if i + 1 < len(self) else (i - 1, i)
        period = 1.0 / self.config.rate_hz
        return se3_log(invert_transform(self.poses_lidar[j]) @ self.poses_lidar[k]) / period
