"""Scene kinds of the simulator: layouts, terrain, road, objects and the scene built along it.

A layout (``SceneStyle``; the kinds are ``SCENES``, their settings ``LAYOUTS``) sets the road's
shape and what lines it. ``Terrain`` is the ground height field (a sum of three
long-wavelength sinusoids, with its own ray intersection), ``Road`` the centre line (straights,
clothoid-eased arcs). ``build_scene`` places along the whole road, from the seed, building
facades on both sides with gaps (some with glass windows), parked cars, poles, trees (trunk
cylinder plus ellipsoid crown) and the traffic (moving cars, outliers for registration);
``_clutter`` adds the kerbs, fences and bushes of the layouts other than the original street.
The object tables are ``Boxes``, ``Cylinders``, ``Ellipsoids`` and ``Traffic``;
``traffic_boxes`` puts the traffic on the road at a time, and ``SpatialIndex`` finds the objects
within range of a point. Every kind of object draws from a random stream of its own
(``[seed, 4..8, side or lane]``, ``[seed, 21..24, side]``), so the original street's seeds give
the same scene as before the other layouts existed.

Part of ``data/simulate.py`` (which re-exports the public names).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import List, Optional, Tuple

import numpy as np
from scipy.spatial import cKDTree

from .sim_config import SimConfig


#: Surface class of each returned point (``Simulator.scan_with_labels``), index = label value.
SURFACE_CLASSES: Tuple[str, ...] = (
    "ground", "building", "pole", "trunk", "crown", "parked_car", "moving_car", "bush", "fence",
    "kerb")
(GROUND, BUILDING, POLE, TRUNK, CROWN, PARKED_CAR, MOVING_CAR, BUSH, FENCE,
 KERB) = range(len(SURFACE_CLASSES))
#: Labels of surfaces that do not move (everything but moving cars).
STATIC_LABELS: Tuple[int, ...] = (GROUND, BUILDING, POLE, TRUNK, CROWN, PARKED_CAR, BUSH, FENCE,
                                  KERB)

#: (lateral offset from the road centre line, metres, left positive; direction along the road)
#: of the lanes moving cars drive in.
_TRAFFIC_LANES = ((-5.25, +1.0), (1.75, -1.0), (5.25, -1.0))
_ROAD_PRE = 150.0        # road (and scene) before the start, metres
ROAD_POST = 200.0       # road beyond the farthest reachable point
ROAD_DS = 0.25          # centre-line sampling step
TRAFFIC_SPEED = (6.0, 14.0)   # lane speeds of the moving cars, m/s


# ------------------------------------------------------------------------------------------------
# Scene layouts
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
LAYOUTS = {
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


# ------------------------------------------------------------------------------------------------
# World: terrain, road
# ------------------------------------------------------------------------------------------------


class Terrain:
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


class Road:
    """Centre line sampled every ``ROAD_DS`` m: arc length s, position, heading, curvature.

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
        self.s = np.arange(-_ROAD_PRE, length + ROAD_DS, ROAD_DS)
        self.kappa = np.interp(self.s, ks, kk)
        dtheta = 0.5 * (self.kappa[1:] + self.kappa[:-1]) * ROAD_DS
        theta = np.concatenate([[0.0], np.cumsum(dtheta)])
        theta -= np.interp(0.0, self.s, theta)
        self.theta = theta
        c, sn = np.cos(theta), np.sin(theta)
        x = np.concatenate([[0.0], np.cumsum(0.5 * (c[1:] + c[:-1]) * ROAD_DS)])
        y = np.concatenate([[0.0], np.cumsum(0.5 * (sn[1:] + sn[:-1]) * ROAD_DS)])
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
class Cylinders:
    """Vertical cylinders: axis xy (K, 2), radius, bottom z0, top z1 (K,)."""

    xy: np.ndarray
    radius: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    label: np.ndarray
    albedo: np.ndarray


@dataclass
class Ellipsoids:
    """Axis-aligned ellipsoids: centre (K, 3), radii (K, 3) with rx == ry."""

    center: np.ndarray
    radii: np.ndarray
    label: np.ndarray
    albedo: np.ndarray


@dataclass
class Traffic:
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


def concat_boxes(parts: List[Boxes]) -> Boxes:
    out = Boxes(*(np.concatenate([getattr(p, f) for p in parts])
                  for f in ("center", "half", "yaw", "label", "albedo")))
    if any(p.glass is not None for p in parts):
        out.glass = np.concatenate([p.glass if p.glass is not None else np.zeros(len(p), bool)
                                    for p in parts])
    return out


def take_objects(objs, idx: np.ndarray):
    """The subset idx of an object table (every array field indexed; None fields kept)."""
    return replace(objs, **{f.name: getattr(objs, f.name)[idx] for f in fields(objs)
                            if getattr(objs, f.name) is not None})


class SpatialIndex:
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


# ------------------------------------------------------------------------------------------------
# Building the scene along the road
# ------------------------------------------------------------------------------------------------


def build_scene(seed: int, road: Road, terrain: Terrain, cfg: SimConfig,
                st: SceneStyle = SceneStyle()):
    """Static boxes, cylinders, ellipsoids and the traffic along the whole road.

    Each kind of object is placed on each side of the road by a function of its own, from its
    own random stream; then the rows become the object tables.

    Returns:
        (Boxes, Cylinders, Ellipsoids, Traffic) in world coordinates.
    """
    s_lo, s_hi = road.s_min + 5.0, road.s_max - 5.0
    buildings, parked, poles, trunks, crowns = [], [], [], [], []
    glass, bushes, fences, kerbs = [], [], [], []
    for side_i, side in enumerate((-1.0, 1.0)):
        rows, panes = _buildings(seed, side_i, side, s_lo, s_hi, road, terrain, st)
        buildings += rows
        glass += panes
        parked += _parked_cars(seed, side_i, side, s_lo, s_hi, road, terrain, st)
        poles += _poles(seed, side_i, side, s_lo, s_hi, road, terrain, st)
        tree_trunks, tree_crowns = _trees(seed, side_i, side, s_lo, s_hi, road, terrain, st)
        trunks += tree_trunks
        crowns += tree_crowns
        _clutter(seed, side_i, side, road, terrain, st, bushes, fences, kerbs)

    parts = [_stack_boxes(buildings, BUILDING), _stack_boxes(parked, PARKED_CAR)]
    if fences or kerbs:
        parts += [_stack_boxes(fences, FENCE), _stack_boxes(kerbs, KERB)]
    boxes = concat_boxes(parts)
    if any(glass):
        boxes.glass = np.zeros(len(boxes), bool)
        boxes.glass[:len(glass)] = glass
    cyl_rows = [(*p, POLE) for p in poles] + [(*t, TRUNK) for t in trunks]
    a = np.asarray(cyl_rows, float).reshape(-1, 7)
    cylinders = Cylinders(a[:, 0:2], a[:, 2], a[:, 3], a[:, 4], a[:, 6].astype(np.int8), a[:, 5])
    e = np.asarray([(*c, CROWN) for c in crowns] + [(*b, BUSH) for b in bushes],
                   float).reshape(-1, 8)
    ellipsoids = Ellipsoids(e[:, 0:3], e[:, 3:6], e[:, 7].astype(np.int8), e[:, 6])
    return boxes, cylinders, ellipsoids, _traffic(seed, road, cfg)


def _buildings(seed: int, side_i: int, side: float, s_lo: float, s_hi: float, road: Road,
               terrain: Terrain, st: SceneStyle) -> Tuple[List[Tuple], List[bool]]:
    """A row of facades with gaps (side streets, open lots) on one side: box rows
    (x, y, z, hx, hy, hz, yaw, albedo) and whether each has glass windows. Streams
    [seed, 4, side] and [seed, 21, side]."""
    rows, glass = [], []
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
            rows.append((x, y, (bottom + top) / 2, L / 2, depth / 2, (top - bottom) / 2,
                         th, albedo))
            glass.append(has_glass)
        s += L + rng.uniform(0.0, 2.0)
    return rows, glass


def _parked_cars(seed: int, side_i: int, side: float, s_lo: float, s_hi: float, road: Road,
                 terrain: Terrain, st: SceneStyle) -> List[Tuple]:
    """Parked cars in one side's parking lane: box rows (x, y, z, hx, hy, hz, yaw, albedo).
    Stream [seed, 5, side]."""
    rows = []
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
            rows.append((x, y, (bottom + top) / 2, L / 2, W / 2, (top - bottom) / 2, yaw,
                         albedo))
        s += L + rng.uniform(0.6, 3.0)
    return rows


def _poles(seed: int, side_i: int, side: float, s_lo: float, s_hi: float, road: Road,
           terrain: Terrain, st: SceneStyle) -> List[Tuple]:
    """Street lights and signs on one side: cylinder rows (x, y, r, z_lo, z_hi, albedo).
    Stream [seed, 6, side]."""
    rows = []
    rng = np.random.default_rng([seed, 6, side_i])
    s = s_lo + rng.uniform(0.0, 30.0)
    while s < s_hi:
        x, y, _ = road.at(s, side * rng.uniform(9.6, 10.2))
        r, h = rng.uniform(0.08, 0.16), rng.uniform(5.0, 9.0)
        if road.clearance(np.array([x, y])) > 9.0:
            g = terrain.height(x, y)
            rows.append((x, y, r, g - 0.5, g + h, rng.uniform(0.4, 0.7)))
        s += rng.uniform(*st.pole_spacing)
    return rows


def _trees(seed: int, side_i: int, side: float, s_lo: float, s_hi: float, road: Road,
           terrain: Terrain, st: SceneStyle) -> Tuple[List[Tuple], List[Tuple]]:
    """Trees on one side: trunk cylinder rows (x, y, r, z_lo, z_hi, albedo) and crown
    ellipsoid rows (x, y, z, rx, ry, rz, albedo). Stream [seed, 7, side]."""
    trunks, crowns = [], []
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
    return trunks, crowns


def _traffic(seed: int, road: Road, cfg: SimConfig) -> Traffic:
    """The moving cars: per lane one speed (no overtaking within a lane), cars spaced along
    the road at ``cfg.moving_cars_per_km``. Streams [seed, 8, lane]."""
    s0, speed, offset, half, albedo = [], [], [], [], []
    mean_gap = 1000.0 / cfg.moving_cars_per_km if cfg.moving_cars_per_km > 0 else None
    for lane_i, (lane_off, direction) in enumerate(_TRAFFIC_LANES):
        if mean_gap is None:
            break
        rng = np.random.default_rng([seed, 8, lane_i])
        v = rng.uniform(*TRAFFIC_SPEED)
        s = road.s_min + rng.exponential(mean_gap)
        while s < road.s_max:
            s0.append(s)
            speed.append(direction * v)
            offset.append(lane_off + rng.normal(0.0, 0.15))
            half.append((rng.uniform(1.9, 2.45), rng.uniform(0.82, 0.95), rng.uniform(0.68, 0.85)))
            albedo.append(rng.uniform(0.1, 0.9))
            s += 8.0 + rng.exponential(mean_gap)
    return Traffic(np.asarray(s0, float), np.asarray(speed, float), np.asarray(offset, float),
                   np.asarray(half, float).reshape(-1, 3), np.asarray(albedo, float))


def _clutter(seed: int, side_i: int, side: float, road: Road, terrain: Terrain,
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


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Angles wrapped into [-pi, pi)."""
    return (a + np.pi) % (2 * np.pi) - np.pi


def traffic_boxes(tr: Traffic, road: Road, terrain: Terrain, t: float) -> Boxes:
    """World boxes of the moving cars at time t (cars off the road's ends are gone)."""
    s = tr.s0 + tr.speed * t
    keep = (s > road.s_min + 3) & (s < road.s_max - 3)
    s, off = s[keep], tr.offset[keep]
    x, y, th = road.at(s, off)
    yaw = np.where(tr.speed[keep] < 0, th + math.pi, th)
    g = terrain.height(x, y)
    half = tr.half[keep].copy()
    bottom, top = g - 0.2, g + 2 * half[:, 2]
    half[:, 2] = (top - bottom) / 2
    center = np.stack([x, y, (top + bottom) / 2], 1)
    return Boxes(center, half, wrap_angle(yaw), np.full(len(s), MOVING_CAR, np.int8),
                 tr.albedo[keep], ident=np.nonzero(keep)[0])
