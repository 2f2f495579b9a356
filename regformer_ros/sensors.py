"""Which LiDAR is this? Sensor geometry from the user (a preset, rows / FOV / columns) or from
the data (the clouds themselves), and the one line that says what was chosen and why.

Detection (:func:`detect_sensor`) reads, in this order of trust:

1. a ``ring`` field (Velodyne, Ouster, Hesai and Robosense drivers): the channels are the
   distinct ring numbers, each channel's elevation the median over its points;
2. an organised cloud (``height`` > 1, Ouster's and Hesai's organised output): one row per
   channel;
3. scan-line order (KITTI ``.bin`` files and drivers that write channel after channel): the
   azimuth wraps around once per channel, and the runs between wraps are the channels;
4. the elevation histogram: one peak per channel (the least sure: near returns blur the
   peaks of dense sensors, so the count is a guess and the preset is matched on the FOV).

The vertical FOV is the elevation of the top and bottom channel, measured on returns beyond
``FAR_M`` (near returns carry each laser's mounting offset as an elevation error). The result
is matched to :data:`protocol.LIDAR_MODELS` within ``FOV_TOLERANCE_DEG``; with no match it is
a custom geometry of the measured rows and FOV.

ROS-free: the node, ``run``, ``eval`` and ``train`` call it on their first scans.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Callable, List, Optional, Sequence, Tuple

import numpy as np

from .protocol import (HDL64E_ELEVATIONS_DEG, LIDAR_MODELS, SENSOR_PRESETS, SensorConfig,
                       image_width)

#: Returns nearer than this (metres) do not measure a channel's elevation (laser offsets).
FAR_M = 5.0
#: A measured FOV end may lie this much beyond a preset's (calibration, noise), degrees.
FOV_TOLERANCE_DEG = 1.5
#: Channel elevations closer than this (degrees) are one channel (scan-line runs).
SAME_CHANNEL_DEG = 0.12
#: A counted channel number matches a preset of up to 1 / this many channels (the channels that
#: saw only sky, or whose laser is dead, leave no points to count).
MIN_SEEN_CHANNELS = 0.75
#: Fewest points a channel must have to count (rings, runs).
MIN_CHANNEL_POINTS = 20
#: The special values of the ``sensor`` option: detect from the data, or keep the weights'.
AUTO, WEIGHTS = "auto", "weights"
#: sensor auto: clouds whose detections are voted on (one cloud can mislead: cropped,
#: self-filtered, top channels seeing only sky), in the node and every tool
DETECT_VOTES = 3
#: sensor auto: clouds tried for detection before the weights' geometry is kept
DETECT_TRIES = 5


@dataclass(frozen=True)
class SensorDetection:
    """What :func:`detect_sensor` found.

    Attributes:
        geometry: the LiDAR's own geometry (channels as rows, its FOV, its columns).
        preset: the matched ``LIDAR_MODELS`` name, or "" (a custom geometry).
        rows: channels counted (0 where they could not be counted).
        measured: the top and bottom channel's elevation as measured, degrees.
        how: where the channel count came from ("ring field", "organised cloud",
            "scan-line order", "elevation histogram").
    """

    geometry: SensorConfig
    preset: str
    rows: int
    how: str
    measured: Tuple[float, float] = (math.nan, math.nan)

    @property
    def what(self) -> str:
        """The sensor found, in a few words (the preset's label, or a custom geometry)."""
        return (f"{LIDAR_MODELS[self.preset].label} (preset {self.preset})" if self.preset
                else f"a custom {self.geometry.height}-channel sensor (no preset within "
                     f"{FOV_TOLERANCE_DEG:g} deg)")

    def describe(self) -> str:
        g = self.geometry
        what = self.what
        counted = (f"{self.rows} channels from the {self.how}" if self.rows
                   else f"channels not countable, FOV from the {self.how}")
        up, down = self.measured
        return (f"{what}: {counted}, top and bottom channel measured at {up:+.2f} / "
                f"{down:+.2f} deg; geometry {g.height} x {g.width}, {g.fov_up_deg:+.2f} to "
                f"{g.fov_down_deg:+.2f} deg")


def _elevations_deg(xyz: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(N, 3) -> (elevation (N,) degrees, 3D range (N,)); non-finite / zero rows -> NaN."""
    xyz = np.asarray(xyz, dtype=np.float64)[:, :3]
    h = np.hypot(xyz[:, 0], xyz[:, 1])
    r = np.sqrt(h * h + xyz[:, 2] ** 2)
    with np.errstate(invalid="ignore", divide="ignore"):
        el = np.degrees(np.arctan2(xyz[:, 2], h))
    bad = ~np.isfinite(r) | (r <= 0)
    el[bad] = np.nan
    r[bad] = np.nan
    return el, r


def _channel_elevation(el: np.ndarray, r: np.ndarray) -> float:
    """Median elevation of one channel's points, from its far returns where it has enough."""
    far = el[r > FAR_M]
    use = far if len(far) >= MIN_CHANNEL_POINTS else el
    return float(np.median(use)) if len(use) else math.nan


def _merge_channels(elevations: Sequence[float]) -> np.ndarray:
    """Channel elevations, sorted top first, with near-equal ones (partial runs of one
    channel) merged."""
    e = np.sort(np.asarray([v for v in elevations if math.isfinite(v)]))[::-1]
    if len(e) == 0:
        return e
    out = [e[0]]
    for v in e[1:]:
        if out[-1] - v > SAME_CHANNEL_DEG:
            out.append(v)
    return np.asarray(out)


def _scanline_channels(el: np.ndarray, r: np.ndarray, xyz: np.ndarray) -> Optional[np.ndarray]:
    """Channel elevations from scan-line order, or None when the points are not in it."""
    az = np.arctan2(xyz[:, 1], xyz[:, 0])
    ok = np.isfinite(az) & np.isfinite(el)
    az, el, r = az[ok], el[ok], r[ok]
    if len(az) < 16 * MIN_CHANNEL_POINTS:
        return None
    cuts = np.flatnonzero(np.abs(np.diff(az)) > math.pi) + 1
    if len(cuts) < 7:          # fewer than 8 runs: not written channel after channel
        return None
    runs = np.split(np.arange(len(az)), cuts)
    long_runs = [ix for ix in runs if len(ix) >= MIN_CHANNEL_POINTS]
    if len(long_runs) < 8 or sum(len(ix) for ix in long_runs) < 0.9 * len(az):
        return None
    # every run should be one channel: its elevation spread small against the FOV
    spread = np.median([np.subtract(*np.percentile(el[ix], [90, 10])) for ix in long_runs])
    if spread > 1.0:
        return None
    return _merge_channels([_channel_elevation(el[ix], r[ix]) for ix in long_runs])


def _histogram_channels(el: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Channel elevations as the peaks of the elevation histogram (0.05 deg bins)."""
    e = el[np.isfinite(el)]
    if len(e) == 0:
        return e
    lo, hi = math.floor(e.min()) - 1, math.ceil(e.max()) + 1
    n_bins = int(round((hi - lo) / 0.05))
    hist = np.bincount(np.minimum(((e - lo) / 0.05).astype(np.int64), n_bins - 1),
                       minlength=n_bins)
    k = np.convolve(hist, np.ones(3) / 3, mode="same")
    floor = max(5.0, 0.02 * np.median(k[k > 0]))
    mid = k[1:-1]
    peaks = 1 + np.flatnonzero((mid >= k[:-2]) & (mid > k[2:]) & (mid > floor))
    return _merge_channels(lo + 0.05 * (peaks + 0.5))


#: Points :func:`channel_spacing_deg` samples from a scan (evenly); enough for 128 channels.
SPACING_SAMPLE_POINTS = 20000


def channel_spacing_deg(xyz: np.ndarray, level_rotation: Optional[np.ndarray] = None) -> float:
    """The typical elevation step between neighbouring channels of one scan, degrees: the
    median gap between the peaks of the elevation histogram of its returns beyond ``FAR_M``
    (a VLP-16: 2.0, an HDL-32E: 1.33, KITTI's HDL-64E: 0.3-0.35). NaN when fewer than three
    channels show or too few points lie beyond ``FAR_M``. Points without channels (not a
    spinning LiDAR's scan) show noise peaks close together: a small spacing, never a sparse
    sensor's.

    A channel that saw only sky is missing from the peaks, so its two neighbours' gap counts
    double; the median over all gaps is not moved by a few of those. About 1 ms.

    Args:
        xyz: (N, 3+) points in the LiDAR's own frame, or levelled by ``level_rotation``.
        level_rotation: (3, 3) the rotation (LiDAR -> level frame) that levelled ``xyz``; the
            sample is rotated back first, into the frame where each channel has one
            elevation. None: ``xyz`` is in the LiDAR's own frame.
    """
    xyz = np.asarray(xyz)
    q = xyz[:: max(1, len(xyz) // SPACING_SAMPLE_POINTS), :3]
    if level_rotation is not None:
        q = q.astype(np.float64) @ np.asarray(level_rotation, dtype=np.float64)
    q = np.asarray(q, dtype=np.float32)
    h2 = q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1]
    far = np.isfinite(h2) & np.isfinite(q[:, 2]) & (h2 + q[:, 2] * q[:, 2] > FAR_M ** 2)
    if far.sum() < 16 * MIN_CHANNEL_POINTS:
        return math.nan
    el = np.degrees(np.arctan2(q[far, 2], np.sqrt(h2[far]))).astype(np.float64)
    channels = _histogram_channels(el, None)
    if len(channels) < 3:
        return math.nan
    return float(np.median(-np.diff(channels)))


def match_preset(fov_up: float, fov_down: float, rows: int = 0, rows_sure: bool = True) -> str:
    """The ``LIDAR_MODELS`` name that fits what was measured; "" when none does.

    Channels that saw only sky (or only the vehicle) leave no points: a measured FOV may be
    narrower than the sensor's, never wider (by more than ``FOV_TOLERANCE_DEG``). With a
    sure channel count (``rows``, ``rows_sure``) a model fits when the channels it would
    have lost at the two ends, at its mean spacing, make up the difference to its channel
    count (within 5 % and 2 channels) and the measured span is at least 60 % of its FOV;
    without one, both ends must be within
    ``FOV_TOLERANCE_DEG`` and the count (if any) only orders the candidates (log scale).
    Among fits the smallest FOV difference wins."""
    best, best_key = "", None
    for name, m in LIDAR_MODELS.items():
        short_up, short_down = m.fov_up_deg - fov_up, fov_down - m.fov_down_deg
        if short_up < -FOV_TOLERANCE_DEG or short_down < -FOV_TOLERANCE_DEG:
            continue          # wider than the sensor
        if rows and rows_sure:
            spacing = (m.fov_up_deg - m.fov_down_deg) / (m.rows - 1)
            lost = max(0.0, short_up) / spacing + max(0.0, short_down) / spacing
            span = fov_up - fov_down
            if (abs(rows + lost - m.rows) > 0.05 * m.rows + 2 or rows > m.rows
                    or span < 0.6 * (m.fov_up_deg - m.fov_down_deg)):
                continue
        elif short_up > FOV_TOLERANCE_DEG or short_down > FOV_TOLERANCE_DEG:
            continue
        key = (0.0 if (rows_sure or not rows) else abs(math.log(m.rows / rows)),
               abs(short_up) + abs(short_down))
        if best_key is None or key < best_key:
            best, best_key = name, key
    return best


def _ring_fov(ids: np.ndarray, elev: np.ndarray, rows: int) -> Tuple[float, float]:
    """Top and bottom channel elevation from per-ring elevations: measured where the extreme
    rings returned points, else extrapolated along the rings (a straight-line fit of
    elevation on ring number: the channels that saw only sky still have their numbers)."""
    up, down = float(elev.max()), float(elev.min())
    if len(ids) >= 4 and rows > len(ids):
        slope, icpt = np.polyfit(ids.astype(np.float64), elev, 1)
        ends = sorted((icpt, icpt + slope * (rows - 1)))
        up, down = max(up, ends[1]), min(down, ends[0])
    return up, down


def detect_sensor(xyz: np.ndarray, rings: Optional[np.ndarray] = None, organised_rows: int = 0,
                  columns: int = 0, guess_rows: bool = True) -> SensorDetection:
    """Detect a spinning LiDAR's geometry from one cloud in its own frame.

    The channels come from the first source that shows them: the ring field, the cloud's
    organisation, the scan-line order, else the elevation histogram (a guess); then the
    preset that matches them gives the geometry.

    Args:
        xyz: (N, 3+) points in the LiDAR frame (NaN / zero rows are ignored).
        rings: optional (N,) channel number of each point (a ``ring`` field).
        organised_rows: the cloud's ``height`` when it is organised (> 1), else 0.
        columns: the cloud's ``width`` when organised (its firings per revolution), else 0.
        guess_rows: with neither rings, organisation nor scan-line order, use the elevation
            histogram's peak count to choose between presets of one FOV.
    Returns:
        SensorDetection.
    Raises:
        ValueError: too few usable points to tell anything.
    """
    xyz = np.asarray(xyz)
    if xyz.ndim != 2 or xyz.shape[1] < 3:
        raise ValueError(f"points must be (N, 3+), got {xyz.shape}")
    el, r = _elevations_deg(xyz)
    n_ok = int(np.isfinite(el).sum())
    if n_ok < 16 * MIN_CHANNEL_POINTS:
        raise ValueError(f"{n_ok} usable points: too few to detect the sensor")
    found = _channels_from_rings(el, r, rings) if rings is not None else None
    if found is None:
        found = _channels_from_organisation(el, r, organised_rows)
    guessed = False
    if found is None:
        channels = _scanline_channels(el, r, xyz)
        if channels is not None:
            found = (channels, len(channels), "scan-line order", None)
    if found is None:
        channels = _histogram_channels(el, r)
        found = (channels, len(channels) if guess_rows else 0, "elevation histogram", None)
        guessed = True
    channels, rows, how, ring_fov = found
    if len(channels) < 2:
        raise ValueError("the points do not show two distinct channels: not a spinning LiDAR "
                         "scan (give the sensor explicitly)")
    up, down = ring_fov or (float(channels[0]), float(channels[-1]))
    preset = match_preset(up, down, rows, rows_sure=not guessed)
    if guessed and preset:
        rows = 0      # the histogram's count chose among presets; it is not a measurement
    if preset:
        geometry = LIDAR_MODELS[preset].geometry()
        if columns:
            geometry = replace(geometry, width=image_width(columns))
    else:
        n = rows or len(channels)
        geometry = SensorConfig(height=max(2, n), width=image_width(columns or 1792),
                                fov_up_deg=round(up, 2), fov_down_deg=round(down, 2))
    return SensorDetection(geometry, preset, rows, how, (up, down))


# The sources of ``detect_sensor``'s channels: each gives (channels (C,) elevations in degrees,
# top first; rows, the channel count measured; how, the source's name; ring_fov, the top and
# bottom channel's elevation from channel numbers, or None), or None where it shows nothing.

def _channels_from_rings(el: np.ndarray, r: np.ndarray, rings: np.ndarray):
    """The channels from a ``ring`` field: rings (N,) beside the points' elevations el (N,)
    and ranges r (N,)."""
    rings = np.asarray(rings).reshape(-1)
    if len(rings) != len(el):
        raise ValueError(f"{len(rings)} ring values for {len(el)} points")
    ok = np.isfinite(el) & np.isfinite(rings.astype(np.float64))
    ids, counts = np.unique(rings[ok].astype(np.int64), return_counts=True)
    keep = ids[counts >= MIN_CHANNEL_POINTS]
    if len(keep) < 2:
        return None
    elev = np.asarray([_channel_elevation(el[ok][rings[ok] == i], r[ok][rings[ok] == i])
                       for i in keep])
    # a channel that never returned (sky) still exists: the ring numbers count it
    rows = max(len(keep), int(ids.max()) + 1 if ids.min() >= 0 else len(keep))
    return np.sort(elev)[::-1], rows, "ring field", _ring_fov(keep, elev, rows)


def _channels_from_organisation(el: np.ndarray, r: np.ndarray, organised_rows: int):
    """The channels of an organised cloud (``organised_rows`` > 1 rows of equal length)."""
    if organised_rows <= 1 or len(el) % organised_rows:
        return None
    rows_idx = np.repeat(np.arange(organised_rows), len(el) // organised_rows)
    elev = np.asarray([_channel_elevation(el[rows_idx == i], r[rows_idx == i])
                       if np.isfinite(el[rows_idx == i]).sum() >= MIN_CHANNEL_POINTS
                       else math.nan for i in range(organised_rows)])
    seen = np.isfinite(elev)
    if seen.sum() < 2:
        return None
    return (np.sort(elev[seen])[::-1], organised_rows, "organised cloud",
            _ring_fov(np.flatnonzero(seen), elev[seen], organised_rows))


def sensor_from_options(name: str = AUTO, rows: int = 0, fov: Sequence[float] = (),
                        columns: int = 0) -> Optional[SensorConfig]:
    """The sensor the user asked for -> its geometry, or None for "detect" / "weights".

    Args:
        name: a ``SENSOR_PRESETS`` name, "auto" (detect from the data; rows / fov / columns
            then override what is detected) or "weights" (the geometry stored with the
            weights).
        rows, fov (up, down degrees), columns: explicit values; with name "auto" all three of
            rows and fov make a complete geometry (no detection).
    Raises:
        ValueError: an unknown name or an impossible geometry.
    """
    name = (name or AUTO).strip().lower()
    fov = tuple(float(v) for v in fov)
    if fov and len(fov) != 2:
        raise ValueError(f"a FOV is two values (up, down degrees), got {len(fov)}")
    if name in (AUTO, WEIGHTS):
        if name == AUTO and rows and fov:
            return SensorConfig(height=int(rows), width=image_width(columns or 1792),
                                fov_up_deg=fov[0], fov_down_deg=fov[1])
        return None
    if name not in SENSOR_PRESETS:
        raise ValueError(f"unknown sensor {name!r}; known: {', '.join(sorted(SENSOR_PRESETS))}, "
                         f"{AUTO}, {WEIGHTS}")
    return apply_overrides(SENSOR_PRESETS[name], rows, fov, columns)


def apply_overrides(geometry: SensorConfig, rows: int = 0, fov: Sequence[float] = (),
                    columns: int = 0) -> SensorConfig:
    """A detected geometry with the user's explicit rows / fov / columns put over it."""
    over = {}
    if rows:
        over["height"] = int(rows)
    if fov:
        over["fov_up_deg"], over["fov_down_deg"] = (float(v) for v in fov)
    if columns:
        over["width"] = image_width(columns)
    return replace(geometry, **over) if over else geometry


def preset_names() -> Tuple[str, ...]:
    """Every name the sensor option takes."""
    return (AUTO, WEIGHTS) + tuple(sorted(SENSOR_PRESETS))


def detect_cloud_msg(msg) -> SensorDetection:
    """Detect the LiDAR from one sensor_msgs/PointCloud2 (rclpy or rosbags) as the node
    does: its ``ring`` field where there is one, an organised cloud's rows (NaN padding
    kept), else the points alone. Raises ValueError (or ``PointCloud2Error``) when it
    cannot tell."""
    from .ros.pointcloud2 import decode, field_names

    rings = None
    organised = int(msg.height) > 1
    if "ring" in field_names(msg):
        arr = decode(msg, ("x", "y", "z", "ring"))
        xyz, rings = arr[:, :3], arr[:, 3]
    else:     # an organised cloud keeps its NaN padding: row = channel
        xyz = decode(msg, ("x", "y", "z"), skip_nans=not organised)
    return detect_sensor(xyz, rings,
                         organised_rows=int(msg.height) if organised and rings is None else 0,
                         columns=int(msg.width) if organised else 0)


class StreamDetection:
    """Detection over a stream's first clouds, one cloud at a time: the one home of the
    stopping rule (DETECT_VOTES clouds detected, or DETECT_TRIES tried) and the vote, which
    the node (cloud by cloud) and the tools (``detect_over``) share."""

    def __init__(self):
        self.found: List[SensorDetection] = []
        self.tries = 0
        self.last_error: Optional[ValueError] = None

    def add(self, detect: Callable[[], SensorDetection]) -> bool:
        """Try one more cloud (``detect()``, a ValueError meaning "not from this cloud")
        -> whether the stream is decided (``done``)."""
        self.tries += 1
        try:
            self.found.append(detect())
        except ValueError as exc:
            self.last_error = exc
        return self.done

    @property
    def done(self) -> bool:
        return len(self.found) >= DETECT_VOTES or self.tries >= DETECT_TRIES

    def result(self) -> Tuple[SensorDetection, str, int]:
        """(the voted detection, disagreement note or "", clouds detected). Raises ValueError
        when no cloud told anything (with the last reason)."""
        if not self.found:
            raise ValueError(f"no cloud told the sensor ({self.last_error or 'no clouds'})")
        best, note = vote_detections(self.found)
        return best, note, len(self.found)


def detect_over(clouds, detect=detect_sensor) -> Tuple[SensorDetection, str, int]:
    """Detections over the first clouds of a stream, as the node makes them: up to
    DETECT_TRIES clouds of ``clouds`` (an iterable) tried with ``detect`` until DETECT_VOTES
    gave one, then voted on -> (detection, disagreement note or "", clouds detected).
    Raises ValueError when none of them told anything (with the last reason)."""
    vote = StreamDetection()
    for cloud in clouds:
        if vote.add(lambda: detect(cloud)):
            break
    return vote.result()


def vote_detections(found: Sequence[SensorDetection]) -> Tuple[SensorDetection, str]:
    """Several clouds' detections -> (the one most of them agree on, a note on the
    disagreement or "" when they all agree).

    A preset counts by its name, a custom geometry by its rows and FOV (to 0.5 deg). One
    cloud can mislead (cropped, self-filtered, the top channels seeing only sky): the
    majority wins; on a tie a preset wins over a custom geometry, then the earlier cloud.
    Raises ValueError for no detections.
    """
    if not found:
        raise ValueError("no detections to vote on")

    def key(d: SensorDetection):
        g = d.geometry
        return ("preset", d.preset) if d.preset else (
            "custom", g.height, round(2 * g.fov_up_deg) / 2, round(2 * g.fov_down_deg) / 2)

    keys = [key(d) for d in found]
    counts = {k: keys.count(k) for k in keys}
    best = max(range(len(found)), key=lambda i: (counts[keys[i]], keys[i][0] == "preset", -i))
    if len(counts) == 1:
        return found[best], ""
    others = sorted({d.what for d, k in zip(found, keys) if k != keys[best]})
    return found[best], (f"{counts[keys[best]]} of {len(found)} clouds agree; the others gave "
                         + "; ".join(others))


# ------------------------------------------------------- clouds as a Velodyne driver writes them

#: the fields of a Velodyne driver's 32-byte point (``velodyne_points``)
VELODYNE_FIELDS = ("x", "y", "z", "intensity", "ring", "reserved0", "reserved1", "reserved2")


def laser_elevations_deg(scan: np.ndarray) -> np.ndarray:
    """The lasers' elevations (degrees, ascending) of the sensor that recorded ``scan``
    (N, 3+): the model detected from its points alone (``sensors.detect_sensor``, as the
    node does without a ring field), with its nominal laser table (the HDL-64E's, else
    evenly spaced over the model's FOV)."""
    d = detect_sensor(scan[:, :3])
    if not d.preset:
        g = d.geometry
        return np.linspace(g.fov_down_deg, g.fov_up_deg, g.height)
    m = LIDAR_MODELS[d.preset]
    if m.rows == len(HDL64E_ELEVATIONS_DEG) and d.preset in ("hdl64e", "kitti"):
        return np.sort(np.asarray(HDL64E_ELEVATIONS_DEG))
    return np.linspace(m.fov_down_deg, m.fov_up_deg, m.rows)


def velodyne_points(scan: np.ndarray, lasers_deg: np.ndarray) -> np.ndarray:
    """(N, 4) -> (N, 8) float32: x y z intensity ring and 3 reserved floats (32 bytes).

    ``ring`` is what a driver writes: each point's laser (the nearest of ``lasers_deg``,
    ascending), numbered from the lowest as Velodyne does: what ``benchmarks/node_rate.py``
    sends the node (the elevation binned at 0.42 deg instead made the node detect a 72-86
    channel custom sensor on the real drives)."""
    out = np.zeros((len(scan), 8), dtype=np.float32)
    out[:, :4] = scan[:, :4]
    elev = np.degrees(np.arctan2(scan[:, 2], np.hypot(scan[:, 0], scan[:, 1])))
    out[:, 4] = np.searchsorted((lasers_deg[1:] + lasers_deg[:-1]) / 2, elev)
    return out
