"""Multi-level loss with learnable uncertainty weights (spec section 6).

Per level l: L_l = L_trans exp(-k_t) + k_t + L_rot exp(-k_r) + k_r, with
L_trans = ||t_l - t_gt||_1 and L_rot = ||q_l / ||q_l|| - q_gt||_2, where q_gt's sign is
flipped into the estimate's hemisphere (q and -q are the same rotation).
Total = sum_l w_l L_l with w = (1.6, 0.8, 0.4, 0.2) for levels 3, 2, 1, 0.
Optional (not in the paper; for the Procrustes pose solver): + corr_weight * sum over levels of
the mean L1 distance (metres) between the soft correspondences and the true target positions.
"""
from __future__ import annotations

from typing import Dict, Sequence, Tuple

import torch
import torch.nn as nn

from .quaternion import quat_normalize, quat_rotate


def pose_errors(q: torch.Tensor, t: torch.Tensor, q_ref: torch.Tensor, t_ref: torch.Tensor
                ) -> Tuple[torch.Tensor, torch.Tensor]:
    """The pose loss's two terms against a reference pose (ground truth, or a teacher's).

    Args:
        q: (B, 4) quaternions (normalised here); t: (B, 3).
        q_ref: (B, 4) unit quaternions; t_ref: (B, 3).
    Returns:
        (mean_b |t - t_ref|_1, mean_b |q - s q_ref|_2), s the sign that aligns q_ref with q.
    """
    qn = quat_normalize(q)
    sign = torch.where((qn * q_ref).sum(-1, keepdim=True) < 0, -1.0, 1.0)
    return (t - t_ref).abs().sum(-1).mean(), (qn - sign * q_ref).norm(dim=-1).mean()


class RegFormerLoss(nn.Module):
    """Holds the learnable k_t, k_r (shared across levels, as in PWCLO-Net)."""

    def __init__(self, level_weights: Sequence[float] = (1.6, 0.8, 0.4, 0.2),
                 k_t_init: float = 0.0, k_r_init: float = -2.5, corr_weight: float = 0.0):
        super().__init__()
        self.level_weights = tuple(level_weights)
        self.corr_weight = float(corr_weight)
        self.k_t = nn.Parameter(torch.tensor(float(k_t_init)))
        self.k_r = nn.Parameter(torch.tensor(float(k_r_init)))

    def forward(self, quats: Sequence[torch.Tensor], trans: Sequence[torch.Tensor],
                q_gt: torch.Tensor, t_gt: torch.Tensor, matches: Sequence = ()
                ) -> Tuple[torch.Tensor, Dict[str, float]]:
        """
        Args:
            quats, trans: per-level estimates [level 3, 2, 1, 0], each (B, 4) / (B, 3).
            q_gt: (B, 4) ground-truth unit quaternions; t_gt: (B, 3).
            matches: optional soft correspondences of the finest len(matches) levels, coarsest
                first (so the last is level 0), each (source xyz (B,N,3), match (B,N,3), has_match (B,N)); with
                ``corr_weight`` > 0 each adds corr_weight * mean_i |match_i - (R_gt x_i + t_gt)|_1
                over its matched tokens.
        Returns:
            total loss (scalar tensor), and a dict of per-level float terms for logging.
        """
        if len(quats) != len(self.level_weights):
            raise ValueError(f"expected {len(self.level_weights)} levels, got {len(quats)}")
        total = q_gt.new_zeros(())
        stats: Dict[str, float] = {}
        for lvl, (w, q, t) in enumerate(zip(self.level_weights, quats, trans)):
            l_trans, l_rot = pose_errors(q, t, q_gt, t_gt)
            L = l_trans * torch.exp(-self.k_t) + self.k_t + l_rot * torch.exp(-self.k_r) + self.k_r
            total = total + w * L
            name = 3 - lvl
            stats[f"trans{name}"] = float(l_trans.detach())
            stats[f"rot{name}"] = float(l_rot.detach())
        if self.corr_weight > 0:
            for i, (x, y, ok) in enumerate(matches):
                lvl = len(matches) - 1 - i
                gt = quat_rotate(q_gt.to(x.dtype), x) + t_gt.to(x.dtype).unsqueeze(1)
                okf = ok.to(y.dtype)
                l_corr = ((y - gt).abs().sum(-1) * okf).sum() / okf.sum().clamp_min(1.0)
                total = total + self.corr_weight * l_corr
                stats[f"corr{lvl}"] = float(l_corr.detach())
        stats["k_t"] = float(self.k_t.detach())
        stats["k_r"] = float(self.k_r.detach())
        return total, stats
