"""Cylindrical projection: points -> H x W x 3 range image of raw xyz + projection mask.

Spec section 1. Column ``u`` from azimuth ``atan2(y, x)`` over 360 deg / W (u = 0 looks
backwards, u = W / 2 looks forward along +x, azimuth decreasing to the right as in a
range image seen from the sensor); row ``v`` from elevation ``asin(z / r)`` over
FOV / (H - 1), row 0 at the top (fov_up). Points outside the vertical FOV are dropped (or
clamped, by config), points farther than ``max_range`` horizontally are dropped, and when
several points fall into one pixel the nearest wins; ties go to the lowest point index, so
the result is deterministic on every device. Empty pixels are all zeros.

The same ``pixel_coords`` helper re-projects warped token positions during refinement.
"""
from __future__ import annotations

import math
from typing import Optional, Tuple

import torch

from ..protocol import SensorConfig

#: The large negative number that stands for -inf in attention masks (finite so that a
#: fully masked row gives no NaN; exp() of it is exactly 0 in fp32 and bf16).
MASK_NEG = -1e9


def mask_value(dtype: torch.dtype) -> float:
    """MASK_NEG, or a finite stand-in that does not overflow ``dtype`` (fp16 under autocast)."""
    return max(MASK_NEG, torch.finfo(dtype).min / 4)


def pixel_coords(xyz: torch.Tensor, sensor: SensorConfig, rng: Optional[torch.Tensor] = None
                 ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Integer pixel coordinates of points on the sensor's (H x W) cylinder.

    Args:
        xyz: (..., 3) points in the sensor frame.
        sensor: the projection geometry.
        rng: optional (...) precomputed 3D range of the points (saves a square root).
    Returns:
        row (...) long, col (...) long in [0, W), in_fov (...) bool (False when the point is
        more than half a row outside the vertical FOV; row is then clamped to the border).
    """
    H, W = sensor.height, sensor.width
    x, y, z = xyz.unbind(-1)
    if rng is None:
        rng = torch.sqrt(x * x + y * y + z * z)
    azimuth = torch.atan2(y, x)  # (-pi, pi]
    elevation = torch.asin((z / rng.clamp_min(1e-6)).clamp_(-1.0, 1.0))
    fov_up = math.radians(sensor.fov_up_deg)
    fov_down = math.radians(sensor.fov_down_deg)
    # column: azimuth pi (behind) -> 0, azimuth 0 (ahead) -> W/2; azimuth -pi wraps to 0
    col = (azimuth.mul_(-0.5 * W / math.pi).add_(0.5 * W)).floor_().long()
    col = torch.where(col >= W, col - W, col)
    # row: fov_up -> 0, fov_down -> H - 1, one row per (FOV / (H - 1))
    row = elevation.sub_(fov_up).mul_(-(H - 1) / (fov_up - fov_down)).round_().long()
    in_fov = (row >= 0) & (row <= H - 1)
    return row.clamp_(0, H - 1), col, in_fov


def project(points: torch.Tensor, sensor: SensorConfig, valid: Optional[torch.Tensor] = None
            ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Batched cylindrical projection with nearest-point collision rule.

    Args:
        points: (B, N, 3+) float points (extra columns such as intensity are ignored).
            Scans with different point counts are padded; padding rows are marked in
            ``valid`` or are all-zero (x = y = z = 0 counts as "no point").
        sensor: projection geometry.
        valid: optional (B, N) bool, False for padding rows.
    Returns:
        image: (B, H, W, 3) raw xyz per pixel, zeros where empty.
        mask: (B, H, W) float, 0 where a pixel holds a point, MASK_NEG where it is empty.
    """
    if points.dim() != 3 or points.shape[-1] < 3:
        raise ValueError(f"points must be (B, N, 3+), got {tuple(points.shape)}")
    B, N = points.shape[:2]
    H, W = sensor.height, sensor.width
    xyz = points[..., :3]
    finite = torch.isfinite(xyz).all(-1)
    xyz = torch.where(finite[..., None], xyz, torch.zeros_like(xyz))
    keep = finite & (xyz != 0).any(-1)
    if valid is not None:
        keep &= valid.to(torch.bool)
    x, y, z = xyz.unbind(-1)
    horiz2 = x * x + y * y
    rng = torch.sqrt(horiz2 + z * z)
    keep &= (horiz2 <= sensor.max_range ** 2) & (rng >= sensor.min_range)
    row, col, in_fov = pixel_coords(xyz, sensor, rng)
    if not sensor.clamp_fov:
        keep &= in_fov

    n_pix = B * H * W
    batch = torch.arange(B, device=points.device).unsqueeze(1)
    # flat pixel index over the whole batch; dropped points go to a dump slot n_pix
    pix = torch.where(keep, (batch * H + row) * W + col, n_pix).view(-1)
    rng = torch.where(keep, rng, float("inf")).view(-1)
    # nearest point per pixel: min range, then lowest index among equal ranges (deterministic).
    # No boolean indexing: masked selects (nonzero) cost more than the scatters themselves.
    best = torch.full((n_pix + 1,), float("inf"), dtype=rng.dtype, device=points.device)
    best.scatter_reduce_(0, pix, rng, reduce="amin", include_self=True)
    big = B * N
    idx = torch.arange(big, device=points.device)
    cand = torch.where(rng == best.gather(0, pix), idx, big)
    winner = torch.full((n_pix + 1,), big, dtype=torch.long, device=points.device)
    winner.scatter_reduce_(0, pix, cand, reduce="amin", include_self=True)
    winner = winner[:n_pix]
    filled = winner < big
    image = xyz.reshape(-1, 3).index_select(0, winner.clamp(max=big - 1)) * filled.unsqueeze(-1).to(xyz.dtype)
    zero = torch.zeros((), dtype=points.dtype, device=points.device)
    mask = torch.where(filled, zero, zero + MASK_NEG)
    return image.view(B, H, W, 3), mask.view(B, H, W)


def pad_batch(clouds, device=None, dtype=torch.float32) -> Tuple[torch.Tensor, torch.Tensor]:
    """Stack clouds of different sizes into a padded batch.

    Args:
        clouds: sequence of (N_b, 3+) arrays or tensors.
    Returns:
        points (B, N_max, 3) and valid (B, N_max) bool.
    """
    ts = [torch.as_tensor(c, dtype=dtype)[:, :3] for c in clouds]
    n_max = max((t.shape[0] for t in ts), default=0)
    out = torch.zeros(len(ts), max(n_max, 1), 3, dtype=dtype)
    valid = torch.zeros(len(ts), max(n_max, 1), dtype=torch.bool)
    for b, t in enumerate(ts):
        out[b, : t.shape[0]] = t
        valid[b, : t.shape[0]] = True
    if device is not None:
        out, valid = out.to(device), valid.to(device)
    return out, valid
