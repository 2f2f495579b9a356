"""Bijective Association Transformer (spec section 3), on the coarsest stage.

1. Rough association: windowed cross-attention in both directions (source queries attend to
   target keys / values and vice versa; mask from the key frame), pre-norm residual + MLP as
   in the Swin block. Windows bound the cost linearly in the number of tokens; alternate blocks
   shift the windows (wrapping around the cylinder). Both directions share weights.
2. All-to-all gathering: every source token i meets every target token k (or its ``k``
   nearest in 3D, the authors' release) through
       r_ik = [x_i, y_k, x_i - y_k, ||x_i - y_k||]                       (10 values)
       s_ik = [cos(f_i, cf_k), cos(n_i, cn_k)]                             (2 values)
       L_ik = MLP_3([f_i, cf_k, r_ik, s_ik]);  fe_i = sum_k L_ik * softmax_k(L_ik)
   where n_i / cn_k are neighbourhood-mean features over the 3 x 3 token neighbourhood
   (HRegNet's neighbourhood similarity). Invalid target tokens get zero weight.
   With ``matches`` (the Procrustes pose solver) the gathering also returns soft correspondences
   y_i = sum_k a_ik y_k, a_ik = softmax_k(a s1_ik + b s2_ik - g |x_i - y_k|) with learnable
   a, b, g, and adds a linear embedding of the displacement y_i - x_i to fe.

The first MLP layer is applied in its decomposed form (W [a, b] = W_a a + W_b b): the
per-token terms are computed once per token instead of once per pair, which is
mathematically the same Linear on the concatenation at a fraction of the cost.
"""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from .projection import mask_value
from .swin import swin_blocks


def neighbourhood_mean(x: torch.Tensor, valid: torch.Tensor, size: int = 3) -> torch.Tensor:
    """Mean of valid tokens' features over a size x size grid neighbourhood.

    Wraps around along the width (cylinder), zero-pads along the height.
    Args: x (B, H, W, C), valid (B, H, W) bool.  Returns (B, H, W, C).
    """
    p = size // 2
    v = valid.unsqueeze(1).to(x.dtype)  # (B,1,H,W)
    xc = x.permute(0, 3, 1, 2) * v
    both = torch.cat((xc, v), 1)
    both = F.pad(both, (p, p, 0, 0), mode="circular")
    both = F.pad(both, (0, 0, p, p))
    s = F.avg_pool2d(both, size, stride=1, divisor_override=1)
    out = s[:, :-1] / s[:, -1:].clamp_min(1.0)
    return out.permute(0, 2, 3, 1)


class CrossAssociation(nn.Module):
    """Rough association: ``depth`` cross-attention blocks run both ways, shared weights."""

    def __init__(self, *, dim: int, heads: int, grid: Tuple[int, int],
                 window: Optional[Tuple[int, int]], depth: int, mlp_ratio: float, qkv_bias: bool,
                 wrap_width: bool):
        super().__init__()
        window = window or grid
        self.blocks = swin_blocks(depth, dim=dim, heads=heads, grid=grid, window=window,
                                  shift=(window[0] // 2, window[1] // 2), mlp_ratio=mlp_ratio,
                                  qkv_bias=qkv_bias, wrap_width=wrap_width)

    def forward(self, fs: torch.Tensor, vs: torch.Tensor, ft: torch.Tensor, vt: torch.Tensor
                ) -> Tuple[torch.Tensor, torch.Tensor]:
        """(B,H,W,C) source / target tokens with (B,H,W) validity -> conditioned (src, tgt)."""
        for blk in self.blocks:
            fs, ft = blk(fs, vs, ft, vt), blk(ft, vt, fs, vs)
        return fs * vs.unsqueeze(-1), ft * vt.unsqueeze(-1)


class AllToAllGather(nn.Module):
    """All-to-all point gathering -> motion embedding fe (B, Ns, C_out)."""

    def __init__(self, dim: int, widths: Sequence[int], xyz_scale: float, k: Optional[int] = None,
                 matches: bool = False):
        super().__init__()
        if len(widths) != 3:
            raise ValueError("the gathering MLP has 3 layers")
        self.dim, self.k, self.xyz_scale = dim, k, xyz_scale
        self.matches = matches
        if matches:
            # soft correspondences: softmax_k(a s1 + b s2 - g |x_i - y_k|) over the targets, with
            # learnable a, b, g (g starts at a 2 m soft nearest neighbour: logits in scaled units)
            self.match_logit_scale = nn.Parameter(torch.tensor([10.0, 0.0]))
            self.match_dist_scale = nn.Parameter(torch.tensor(0.5 / xyz_scale))
            self.disp_proj = nn.Linear(3, widths[2])
        self.fc1 = nn.Linear(2 * dim + 10 + 2, widths[0])
        self.fc2 = nn.Linear(widths[0], widths[1])
        self.fc3 = nn.Linear(widths[1], widths[2])
        self.act = nn.GELU()
        self.out_dim = widths[2]

    def forward(self, fs: torch.Tensor, xs: torch.Tensor, vs: torch.Tensor, ns: torch.Tensor,
                ft: torch.Tensor, xt: torch.Tensor, vt: torch.Tensor, nt: torch.Tensor
                ) -> torch.Tensor:
        """
        Args:
            fs, ft: (B, Ns, C), (B, Nt, C) conditioned features.
            xs, xt: (B, Ns, 3), (B, Nt, 3) token xyz (metres).
            vs, vt: (B, Ns), (B, Nt) bool validity.
            ns, nt: (B, Ns, C), (B, Nt, C) neighbourhood-mean features.
        Returns:
            fe: (B, Ns, C_out), zero at invalid source tokens;
            matches: with ``matches``, (source xyz (B,Ns,3), soft correspondence (B,Ns,3) metres,
                valid (B,Ns)), else None.
        """
        B, Ns, C = fs.shape
        W1 = self.fc1.weight  # (H, 2C + 12): [f_i | cf_k | x_i | y_k | x_i - y_k | d | s1 | s2]
        Wf, Wc = W1[:, :C], W1[:, C:2 * C]
        Wx, Wy, Wd = W1[:, 2 * C:2 * C + 3], W1[:, 2 * C + 3:2 * C + 6], W1[:, 2 * C + 6:2 * C + 9]
        w_dist, w_s1, w_s2 = W1[:, 2 * C + 9], W1[:, 2 * C + 10], W1[:, 2 * C + 11]
        sx, tx = xs * self.xyz_scale, xt * self.xyz_scale
        A = fs @ Wf.T + sx @ (Wx + Wd).T + self.fc1.bias  # (B, Ns, H) per-source-token term
        Bk = ft @ Wc.T + tx @ (Wy - Wd).T                    # (B, Nt, H) per-target-token term
        # cosine similarities in fp32: normalising zero (invalid) tokens in fp16 gives 0/0
        unit = lambda t: F.normalize(t.float(), dim=-1)  # noqa: E731
        fsn, ftn, nsn, ntn = unit(fs), unit(ft), unit(ns), unit(nt)
        full = self.k is None or self.k >= xt.shape[1]
        if full:
            dist = (sx.unsqueeze(2) - tx.unsqueeze(1)).norm(dim=-1)  # (B, Ns, Nt)
            s1 = fsn @ ftn.transpose(1, 2)
            s2 = nsn @ ntn.transpose(1, 2)
            Bg = Bk.unsqueeze(1)                             # (B, 1, Nt, H)
            vk = vt.unsqueeze(1).expand(B, Ns, -1)           # (B, Ns, Nt)
        else:
            d_all = (xs.unsqueeze(2) - xt.unsqueeze(1)).norm(dim=-1).masked_fill(~vt.unsqueeze(1), float("inf"))
            idx = d_all.topk(self.k, dim=-1, largest=False).indices  # (B, Ns, k)
            gather = lambda t: torch.gather(  # noqa: E731  (B, Nt, D) -> (B, Ns, k, D)
                t.unsqueeze(1).expand(B, Ns, -1, -1), 2,
                idx.unsqueeze(-1).expand(-1, -1, -1, t.shape[-1]))
            Bg = gather(Bk)
            dist = (sx.unsqueeze(2) - gather(tx)).norm(dim=-1)
            s1 = (fsn.unsqueeze(2) * gather(ftn)).sum(-1)
            s2 = (nsn.unsqueeze(2) * gather(ntn)).sum(-1)
            vk = torch.gather(vt.unsqueeze(1).expand(B, Ns, -1), 2, idx)
        dt = A.dtype
        # the pair scalars' term [d, s1, s2] @ W as one small matmul (B*Ns*K, 3) @ (3, H):
        # the same sum as three broadcast multiply-adds, but the compiled graph keeps it out of
        # the fused add + GELU loop (13.4 -> 7.4 ms for the gathering, `regformer bench`)
        pair = torch.stack((dist.to(dt), s1.to(dt), s2.to(dt)), -1)            # (B, Ns, K, 3)
        Wp = torch.stack((w_dist, w_s1, w_s2)).to(dt)                          # (3, H)
        h = (pair.reshape(-1, 3) @ Wp).view(*pair.shape[:-1], -1) + A.unsqueeze(2) + Bg
        L = self.fc3(self.act(self.fc2(self.act(h))))      # (B, Ns, K, C_out)
        logits = L.masked_fill(~vk.unsqueeze(-1), mask_value(L.dtype))
        w = torch.softmax(logits, dim=2) * vk.unsqueeze(-1)
        fe = (L * w).sum(2)
        if self.matches:
            a, b = self.match_logit_scale
            ml = a * s1 + b * s2 - self.match_dist_scale * dist.float()
            ml = ml.masked_fill(~vk, mask_value(ml.dtype))
            am = torch.softmax(ml, dim=-1) * vk                     # (B, Ns, K)
            if full:
                yk = am @ tx.float()                                 # (B, Ns, 3)
            else:
                yk = (am.unsqueeze(-1) * gather(tx).float()).sum(2)
            fe = fe + self.disp_proj((yk - sx.float()).to(fe.dtype))
            return fe * vs.unsqueeze(-1), (xs.float(), yk / self.xyz_scale, vs)
        return fe * vs.unsqueeze(-1), None
