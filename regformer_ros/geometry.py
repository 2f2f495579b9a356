"""Quaternions and SE(3): the single home for rotation and transform helpers.

Conventions:
    * quaternions are (w, x, y, z), Hamilton product, unit norm for rotations;
    * a transform T (4 x 4) maps points p -> R p + t;
    * torch functions take batch-first tensors (..., 4) / (..., 3) / (..., 4, 4);
      numpy functions take arrays of the same shapes.
"""
from __future__ import annotations

import math
from typing import Tuple

import numpy as np
import torch

# ---------------------------------------------------------------------------------------------
# torch (differentiable, batched)
# ---------------------------------------------------------------------------------------------


def quat_normalize(q: torch.Tensor, eps: float = 1e-12) -> torch.Tensor:
    """(..., 4) -> (..., 4) unit quaternions."""
    return q / q.norm(dim=-1, keepdim=True).clamp_min(eps)


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b. (..., 4) x (..., 4) -> (..., 4)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (the inverse of a unit quaternion). (..., 4) -> (..., 4)."""
    return q * q.new_tensor([1.0, -1.0, -1.0, -1.0])


def quat_rotate(q: torch.Tensor, p: torch.Tensor) -> torch.Tensor:
    """Rotate points by unit quaternions: q p q^-1.

    Args:
        q: (B, 4) unit quaternions.
        p: (B, ..., 3) points.
    Returns:
        (B, ..., 3) rotated points.
    """
    dt = torch.promote_types(q.dtype, p.dtype)  # autocast may hand over mixed precisions
    q, p = q.to(dt), p.to(dt)
    shape = (q.shape[0],) + (1,) * (p.dim() - 2) + (4,)
    q = q.reshape(shape)
    w, v = q[..., :1], q[..., 1:]
    # Rodrigues form of q p q^-1 (cheaper than two Hamilton products).
    uv = torch.cross(v.expand_as(p), p, dim=-1)
    uuv = torch.cross(v.expand_as(p), uv, dim=-1)
    return p + 2.0 * (w * uv + uuv)


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """(..., 4) unit quaternions -> (..., 3, 3) rotation matrices."""
    q = quat_normalize(q)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ),
        dim=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def compose_qt(q_a: torch.Tensor, t_a: torch.Tensor, q_b: torch.Tensor, t_b: torch.Tensor
               ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Compose (q_a, t_a) after (q_b, t_b): p -> R_a (R_b p + t_b) + t_a.

    This is the refinement update of the spec (section 5) with a = residual, b = coarser
    estimate: q = dq * q_b, t = dq t_b dq^-1 + dt.  Shapes (B, 4), (B, 3).
    """
    q = quat_mul(q_a, q_b)
    t = quat_rotate(q_a, t_b.unsqueeze(1)).squeeze(1) + t_a
    return q, t


def weighted_alignment(a: torch.Tensor, b: torch.Tensor, w: torch.Tensor
                       ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Weighted least-squares rigid alignment (Horn's closed form with quaternions).

    Finds (q, t) minimising sum_i w_i |R(q) a_i + t - b_i|^2. The quaternion is the top
    eigenvector of Horn's 4 x 4 matrix, so no SVD sign fix is needed; computed in float64.
    A row with fewer than 3 positively weighted points, or with coincident points, gets the
    identity rotation (and the translation between the weighted centroids), with finite
    gradients.
    Args: a, b (B, N, 3) corresponding points; w (B, N) non-negative weights.
    Returns: q (B, 4) unit quaternion (w >= 0), t (B, 3), in the dtype of ``a``.
    """
    dt = a.dtype
    a, b = a.double(), b.double()
    w = w.double()
    w = w / w.sum(-1, keepdim=True).clamp_min(1e-12)
    ca = (w.unsqueeze(-1) * a).sum(1)
    cb = (w.unsqueeze(-1) * b).sum(1)
    S = torch.einsum("bn,bni,bnj->bij", w, a - ca.unsqueeze(1), b - cb.unsqueeze(1))  # (B,3,3)
    Sxx, Sxy, Sxz = S[:, 0, 0], S[:, 0, 1], S[:, 0, 2]
    Syx, Syy, Syz = S[:, 1, 0], S[:, 1, 1], S[:, 1, 2]
    Szx, Szy, Szz = S[:, 2, 0], S[:, 2, 1], S[:, 2, 2]
    N = torch.stack((
        torch.stack((Sxx + Syy + Szz, Syz - Szy, Szx - Sxz, Sxy - Syx), -1),
        torch.stack((Syz - Szy, Sxx - Syy - Szz, Sxy + Syx, Szx + Sxz), -1),
        torch.stack((Szx - Sxz, Sxy + Syx, -Sxx + Syy - Szz, Syz + Szy), -1),
        torch.stack((Sxy - Syx, Szx + Sxz, Syz + Szy, -Sxx - Syy + Szz), -1),
    ), -2)
    # eigh's gradient has 1 / (l_i - l_j) terms: a diagonal ramp relative to the entries'
    # scale (m^2; an absolute 1e-9 was nothing next to them) separates the eigenvalues of
    # degenerate inputs and favours the identity among equally good rotations. Rows without
    # support (fewer than 3 weighted points, or coincident ones: S ~ 0) are not solved: they
    # get the identity rotation from a constant matrix, so no NaN reaches their gradient
    # (a torch.where on the output would still multiply the NaN by 0).
    ramp = torch.tensor([1.0, 0.5, 0.25, 0.0], dtype=N.dtype, device=N.device)
    scale = S.detach().abs().flatten(1).amax(-1)                                     # (B,)
    spread = (w.detach().unsqueeze(-1) * (a.detach() - ca.detach().unsqueeze(1)) ** 2).sum(
        (1, 2))
    support = ((w > 0).sum(-1) >= 3) & (scale > 1e-9 * spread.clamp_min(1e-12))
    N = torch.where(support[:, None, None], N + torch.diag_embed(1e-6 * scale[:, None] * ramp),
                    torch.diag(ramp).expand_as(N))
    _, vecs = torch.linalg.eigh(N)
    q = vecs[..., -1]
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    t = cb - quat_rotate(q, ca.unsqueeze(1)).squeeze(1)
    return q.to(dt), t.to(dt)


def qt_to_matrix(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """(B, 4), (B, 3) -> (B, 4, 4) homogeneous transforms."""
    T = torch.zeros(q.shape[:-1] + (4, 4), dtype=q.dtype, device=q.device)
    T[..., :3, :3] = quat_to_matrix(q)
    T[..., :3, 3] = t
    T[..., 3, 3] = 1.0
    return T


# ---------------------------------------------------------------------------------------------
# numpy (float64, for poses, metrics and I/O)
# ---------------------------------------------------------------------------------------------


def matrix_to_quat_np(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternions (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = math.sqrt(tr + 1.0) * 2
            q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
        elif m[1, 1] > m[2, 2]:
            s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
        else:
            s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = q if q[0] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z) -> (..., 3, 3)."""
    return quat_to_matrix(torch.as_tensor(np.asarray(q, dtype=np.float64))).numpy()


def make_transform(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a 4 x 4 transform from a 3 x 3 rotation and a 3-vector (identity where omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Closed-form inverse of (..., 4, 4) rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def euler_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (radians), the ROS / REP-103 convention."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def matrix_to_yaw(R: np.ndarray) -> float:
    """Yaw (radians) of a rotation matrix in the Rz Ry Rx convention."""
    return math.atan2(R[1, 0], R[0, 0])


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees, with the arccos argument clipped to [-1, 1]."""
    c = (np.trace(R) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def transform_points_np(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 transform to (N, 3) points."""
    return p @ T[:3, :3].T + T[:3, 3]
