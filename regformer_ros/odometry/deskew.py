"""Deskewing: move each point of a sweep to one reference time under a constant body twist.

numpy only. ``Odometry`` deskews clouds that carry per-point times (``Scan.times``) with the
velocity of the last pair, then again with the pair's own motion (``deskew_passes``).
"""
from __future__ import annotations

import numpy as np

from ..geometry import skew


def sweep_mid(times: np.ndarray) -> float:
    """Seconds from the stamp to the middle of the sweep that ``times`` (N,) span."""
    return 0.5 * float(times.min() + times.max())


def motion_compensate(points: np.ndarray, times: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Move each point to the scan's reference time under a constant body twist (deskew).

    A point measured ``t`` seconds after the reference time was seen from the pose
    ``P(ref) exp(t xi)``; in the reference frame it is ``exp(t xi) p``.

    Args:
        points: (N, 3) points in the sensor frame at their own times.
        times: (N,) seconds from the reference time (negative = before it).
        xi: (6,) body twist (v m/s, w rad/s) in the sensor frame (``se3_log(inc) / dt``).
    Returns:
        (N, 3) float32 points in the frame at the reference time.
    """
    p = np.asarray(points, dtype=np.float32)[:, :3]
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    v, w = np.asarray(xi[:3], dtype=np.float64), np.asarray(xi[3:], dtype=np.float64)
    a = float(np.linalg.norm(w))
    if a < 1e-9:
        return p + (t[:, None] * v).astype(np.float32)
    # exp(t xi) p = R(t) p + V(t) t v with R = I + sin K + (1 - cos) K^2 (Rodrigues, K the
    # skew matrix of the unit axis) and V t v = t (v + c1 K v + c2 K^2 v): per-point scalars on
    # fixed vectors, so two small matrix products instead of four cross products. The
    # scalars in float64, the products in float32 (the points' own precision).
    K = skew(w / a)
    K2 = K @ K
    th = t * a
    s, c = np.sin(th), np.cos(th)
    with np.errstate(invalid="ignore", divide="ignore"):
        big = np.abs(th) > 1e-9
        c1 = np.where(big, (1.0 - c) / th, 0.5 * th)
        c2 = np.where(big, (th - s) / th, th * th / 6.0)
    out = p + s.astype(np.float32)[:, None] * (p @ K.T.astype(np.float32))
    out += (1.0 - c).astype(np.float32)[:, None] * (p @ K2.T.astype(np.float32))
    sc = np.stack([t, t * c1, t * c2], 1).astype(np.float32)           # (N, 3)
    out += sc @ np.stack([v, K @ v, K2 @ v]).astype(np.float32)       # (3, 3)
    return out
