"""Quaternions and rigid alignment in torch (differentiable, batched): the network's maths.

Conventions (as ``regformer_ros.geometry``, the numpy half): quaternions are (w, x, y, z),
Hamilton product, unit norm for rotations; batch-first tensors (..., 4) / (..., 3) /
(..., 4, 4). The rest of the package is numpy-only: torch stays inside ``model/`` and the
network half of the registration (``registrar``, ``compiled``).
"""
from __future__ import annotations

from typing import Tuple

import torch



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
