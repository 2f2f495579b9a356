"""Pose head (spec section 4) and iterative refinement levels (spec section 5)."""
from __future__ import annotations

from typing import Optional, Sequence, Tuple

import torch
import torch.nn as nn

from .quaternion import compose_qt, quat_normalize, quat_rotate, weighted_alignment
from ..protocol import SensorConfig
from .projection import mask_value, pixel_coords


#: Sentinel coordinate (metres) for padded / invalid cost-volume candidates.
_FAR = 1e6
_FAR_D2 = 0.25 * _FAR * _FAR


def mlp(dims: Sequence[int], act_last: bool = False) -> nn.Sequential:
    """Per-token MLP: Linear + GELU between the given widths (no activation after the last)."""
    layers = []
    for i in range(len(dims) - 1):
        layers.append(nn.Linear(dims[i], dims[i + 1]))
        if i < len(dims) - 2 or act_last:
            layers.append(nn.GELU())
    return nn.Sequential(*layers)


def masked_softmax_tokens(logits: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
    """Softmax over the token axis per channel, invalid tokens excluded.

    Args: logits (B, N, C), valid (B, N) bool.  Returns (B, N, C), zero at invalid tokens.
    """
    w = torch.softmax(logits.masked_fill(~valid.unsqueeze(-1), mask_value(logits.dtype)), dim=1)
    return w * valid.unsqueeze(-1)


class PoseHead(nn.Module):
    """W = softmax_tokens(MLP([FE, F, extra])); v = sum_i fe_i w_i; q = FC1(v)/|FC1(v)|, t = FC2(v).

    Authors' widths: MLP 192 -> 128 -> 64, FC 64 -> 256 -> (4, 3), dropout 0.5 before the FCs.
    The quaternion layer starts at identity (bias (1, 0, 0, 0), small weights) so that an
    untrained residual head leaves the coarser estimate unchanged.
    """

    def __init__(self, *, fe_dim: int, feat_dim: int, hidden: Sequence[int], fc_dim: int,
                 dropout: float, extra_dim: int = 0):
        super().__init__()
        self.weight_mlp = mlp([fe_dim + feat_dim + extra_dim, *hidden, fe_dim])
        self.drop = nn.Dropout(dropout)
        self.fc = nn.Sequential(nn.Linear(fe_dim, fc_dim), nn.GELU())
        self.fc_q = nn.Linear(fc_dim, 4)
        self.fc_t = nn.Linear(fc_dim, 3)
        nn.init.normal_(self.fc_q.weight, std=1e-3)
        with torch.no_grad():
            self.fc_q.bias.copy_(torch.tensor([1.0, 0.0, 0.0, 0.0]))
        nn.init.normal_(self.fc_t.weight, std=1e-3)
        nn.init.zeros_(self.fc_t.bias)

    def forward(self, fe: torch.Tensor, feat: torch.Tensor, valid: torch.Tensor,
                extra: Optional[torch.Tensor] = None
                ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """
        Args:
            fe: (B, N, Cfe) motion embedding; feat: (B, N, Cf) source features;
            valid: (B, N) bool; extra: optional (B, N, Ce) (upsampled coarser weights).
        Returns:
            q (B, 4) unit quaternion, t (B, 3), weight logits (B, N, Cfe).
        """
        parts = [fe, feat] if extra is None else [fe, feat, extra]
        logits = self.weight_mlp(torch.cat(parts, -1))
        w = masked_softmax_tokens(logits, valid)
        v = (fe * w).sum(1)
        h = self.fc(self.drop(v))           # dropout once, before the FCs (spec section 4)
        q = quat_normalize(self.fc_q(h))
        t = self.fc_t(h)
        return q, t, logits


def procrustes_step(dq: torch.Tensor, dt: torch.Tensor, x: torch.Tensor, match: torch.Tensor,
                    has_match: torch.Tensor, conf_logits: torch.Tensor
                    ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Weighted alignment of tokens with their soft matches, then the head's residual on top.

    Args:
        dq, dt: (B, 4), (B, 3) the pose head's output (identity at initialisation).
        x: (B, N, 3) token xyz (metres); match: (B, N, 3) soft correspondences.
        has_match: (B, N) bool; conf_logits: (B, N, 1) per-token confidence logits,
            softmax-normalised over the matched tokens as alignment weights.
    Returns:
        (B, 4), (B, 3): (dq, dt) composed after the alignment (q_a, t_a). A pair with fewer
        than 3 matched tokens gets the identity alignment.
    """
    ok = has_match & (has_match.sum(-1, keepdim=True) >= 3)
    c = conf_logits.squeeze(-1).float()
    c = c.masked_fill(~ok, mask_value(c.dtype))
    wgt = torch.softmax(c, -1) * ok
    # rows without 3 matched tokens have zero weights: weighted_alignment gives them the
    # identity (rotation and, with no weighted centroid, translation) with finite gradients
    qa, ta = weighted_alignment(x.float(), match.float(), wgt)
    return compose_qt(dq, dt, qa.to(dq.dtype), ta.to(dt.dtype))


def upsample_grid(x: torch.Tensor, factor: Tuple[int, int]) -> torch.Tensor:
    """Nearest upsampling of a token grid: (B, H, W, C) -> (B, H*fh, W*fw, C)."""
    fh, fw = factor
    return x.repeat_interleave(fh, dim=1).repeat_interleave(fw, dim=2)


class CostVolume(nn.Module):
    """Cost volume between warped source tokens and their k nearest target tokens.

    Candidates are the target tokens in a (wh x ww) window around the grid cell the warped
    source token re-projects to (width wraps around, height does not); of those the ``k``
    nearest in 3D are kept. Each neighbour gives MLP([f_i, g_k, (y_k - x'_i) s, |y_k - x'_i| s]);
    the k of them are pooled with a per-channel softmax over neighbours.
    """

    def __init__(self, dim: int, out_dim: int, window: Tuple[int, int], k: int, xyz_scale: float,
                 matches: bool = False):
        super().__init__()
        self.window, self.k, self.xyz_scale = window, k, xyz_scale
        self.mlp = mlp([2 * dim + 4, out_dim, out_dim], act_last=True)
        self.score = nn.Linear(out_dim, out_dim)
        # soft-correspondence score of each neighbour (only for the Procrustes solver)
        self.match = nn.Linear(out_dim, 1, bias=False) if matches else None
        wh, ww = window
        dr, dc = torch.meshgrid(torch.arange(wh) - wh // 2, torch.arange(ww) - ww // 2, indexing="ij")
        self.register_buffer("offsets", torch.stack((dr.flatten(), dc.flatten()), -1), persistent=False)

    def forward(self, fs: torch.Tensor, xw: torch.Tensor, vs: torch.Tensor,
                ft: torch.Tensor, xt: torch.Tensor, vt: torch.Tensor,
                row: torch.Tensor, col: torch.Tensor, grid: Tuple[int, int]) -> torch.Tensor:
        """
        Args:
            fs: (B, N, C) source features; xw: (B, N, 3) warped source xyz; vs: (B, N) bool.
            ft: (B, N, C), xt: (B, N, 3), vt: (B, N) target tokens of the same grid.
            row, col: (B, N) long grid cell of each warped source token.
            grid: (H, W) of the token grid (N = H * W).
        Returns:
            cost (B, N, out_dim) embedding, zero at invalid source tokens;
            match (B, N, 3) soft correspondence sum_k softmax_k(score_k) y_k (metres) and
            has_match (B, N) bool (valid source token with a neighbour), or None, None
            when built without ``matches``.
        """
        B, N, C = fs.shape
        H, W = grid
        wh, ww = self.window
        ph, pw = wh // 2, ww // 2
        # Target xyz on a padded grid: circular along the width (the cylinder wraps), a far
        # sentinel along the height and at invalid tokens. A candidate's flat index is then the
        # source cell's base index plus a fixed window offset: no modulo, no validity gather.
        # the neighbour search runs in fp32 whatever the compute dtype (fp16 cannot hold _FAR)
        xt32 = xt.detach().float()
        far = torch.full_like(xt32[..., :1], _FAR).expand_as(xt32)
        grid_xyz = torch.where(vt.unsqueeze(-1), xt32, far).view(B, H, W, 3)
        grid_xyz = torch.cat((grid_xyz[:, :, W - pw:], grid_xyz, grid_xyz[:, :, :pw]), 2)
        Wp = W + 2 * pw
        rows_pad = torch.full((B, ph, Wp, 3), _FAR, dtype=torch.float32, device=xt.device)
        grid_xyz = torch.cat((rows_pad, grid_xyz, rows_pad), 1)        # (B, H+2ph, Wp, 3)
        Np = (H + 2 * ph) * Wp
        offsets = (self.offsets[:, 0] + ph) * Wp + self.offsets[:, 1] + pw   # (K,)
        base = row * Wp + col + torch.arange(B, device=row.device).unsqueeze(1) * Np  # (B, N)
        cand = (base.unsqueeze(-1) + offsets).view(-1)                  # (B*N*K,)
        # coordinates gathered one at a time (structure of arrays): contiguous and cheaper
        # than gathering 3-vectors and reducing over a last axis of size 3
        planes = grid_xyz.reshape(-1, 3).T.contiguous()                 # (3, B*Np)
        xd = xw.detach().float()
        d2 = None
        for a in range(3):
            diff = planes[a].index_select(0, cand).view(B, N, -1) - xd[..., a:a + 1]
            d2 = diff * diff if d2 is None else d2.addcmul_(diff, diff)  # (B, N, K)
        k = min(self.k, d2.shape[-1])
        dk, sel = d2.topk(k, dim=-1, largest=False)                     # (B, N, k)
        nb_ok = dk < _FAR_D2
        # padded-grid index -> target token index
        pidx = torch.gather(cand.view(B, N, -1), 2, sel) - (base - row * Wp - col).unsqueeze(-1)
        prow, pcol = pidx // Wp - ph, pidx % Wp - pw
        nb = (prow.clamp(0, H - 1) * W + pcol % W).view(B, -1)           # (B, N*k)
        g_xyz = torch.gather(xt, 1, nb.unsqueeze(-1).expand(-1, -1, 3)).view(B, N, k, 3)
        g_f = torch.gather(ft, 1, nb.unsqueeze(-1).expand(-1, -1, C)).view(B, N, k, C)
        off = (g_xyz - xw.unsqueeze(2)) * self.xyz_scale
        feats = torch.cat((fs.unsqueeze(2).expand(-1, -1, k, -1), g_f, off,
                           off.norm(dim=-1, keepdim=True)), -1)
        h = self.mlp(feats)                                   # (B, N, k, out)
        s = self.score(h)
        s = s.masked_fill(~nb_ok.unsqueeze(-1), mask_value(s.dtype))
        w = torch.softmax(s, dim=2) * nb_ok.unsqueeze(-1)
        if self.match is None:
            return (h * w).sum(2) * vs.unsqueeze(-1), None, None
        m = self.match(h).squeeze(-1).masked_fill(~nb_ok, mask_value(h.dtype))
        a = torch.softmax(m.float(), dim=2) * nb_ok
        match = (a.unsqueeze(-1) * g_xyz.float()).sum(2)                 # (B, N, 3)
        has_match = nb_ok.any(-1) & vs
        return (h * w).sum(2) * vs.unsqueeze(-1), match, has_match


class RefineLevel(nn.Module):
    """One PWC-style refinement level: warp, re-project, cost volume, upsample, residual pose.

    By default (the paper) the residual (dq, dt) comes from the pose head alone. With
    ``procrustes`` (``RegFormerConfig.pose_solver="procrustes"``) the level first aligns the warped source tokens with their soft
    correspondences in the target (weighted Horn / Kabsch, weights = per-token confidences
    softmax-normalised over tokens), then applies the pose head's residual on top.
    """

    def __init__(self, *, dim: int, coarse_fe_dim: int, fe_dim: int, factor: Tuple[int, int],
                 stride: Tuple[int, int], window: Tuple[int, int], k: int, xyz_scale: float,
                 head_hidden: Sequence[int], fc_dim: int, dropout: float, sensor: SensorConfig,
                 procrustes: bool = False):
        super().__init__()
        self.factor, self.stride, self.sensor = factor, stride, sensor
        grid_w = sensor.width // stride[1]
        # the width wraps around: a window wider than the grid would visit tokens twice
        window = (window[0], min(window[1], grid_w if grid_w % 2 else grid_w - 1))
        self.cost = CostVolume(dim, fe_dim, window, k, xyz_scale, matches=procrustes)
        self.fe_mlp = mlp([fe_dim + coarse_fe_dim + dim, fe_dim, fe_dim])
        self.head = PoseHead(fe_dim=fe_dim, feat_dim=dim, hidden=head_hidden, fc_dim=fc_dim,
                             dropout=dropout, extra_dim=coarse_fe_dim)
        # per-token alignment weights (softmax over tokens: no bias)
        self.confidence = nn.Linear(fe_dim, 1, bias=False) if procrustes else None

    def forward(self, q: torch.Tensor, t: torch.Tensor, src, tgt, fe_coarse: torch.Tensor,
                w_coarse: torch.Tensor):
        """
        Args:
            q, t: (B, 4), (B, 3) current estimate.
            src, tgt: (feat (B,H,W,C), xyz (B,H,W,3), valid (B,H,W)) of this level's stage.
            fe_coarse, w_coarse: (B, Hc, Wc, Cc) coarser motion embedding and weight logits.
        Returns:
            q_l (B,4), t_l (B,3), fe (B,H,W,Cfe), weight logits (B,H,W,Cfe), and for the
            Procrustes solver the soft correspondences (source xyz (B,N,3), match (B,N,3),
            has_match (B,N)) for the auxiliary correspondence loss (None otherwise).
        """
        fs, xs, vs = src
        ft, xt, vt = tgt
        B, H, W, C = fs.shape
        xw = quat_rotate(q, xs.view(B, -1, 3)) + t.unsqueeze(1)   # warp: p' = q p q^-1 + t
        prow, pcol, _ = pixel_coords(xw.detach(), self.sensor)    # re-project (full res)
        row = (prow // self.stride[0]).clamp(0, H - 1)
        col = (pcol // self.stride[1]) % W
        cost, match, has_match = self.cost(fs.view(B, -1, C), xw, vs.view(B, -1), ft.view(B, -1, C),
                                           xt.view(B, -1, 3), vt.view(B, -1), row, col, (H, W))
        fe_up = upsample_grid(fe_coarse, self.factor).view(B, H * W, -1)
        w_up = upsample_grid(w_coarse, self.factor).view(B, H * W, -1)
        vflat = vs.view(B, -1)
        fe = self.fe_mlp(torch.cat((cost, fe_up, fs.view(B, -1, C)), -1)) * vflat.unsqueeze(-1)
        dq, dt, logits = self.head(fe, fs.view(B, -1, C), vflat, extra=w_up)
        if match is not None:
            dq, dt = procrustes_step(dq, dt, xw.detach(), match, has_match, self.confidence(fe))
        q_l, t_l = compose_qt(dq, dt, q, t)                         # q = dq q; t = dq t dq^-1 + dt
        m = None if match is None else (xs.view(B, -1, 3), match, has_match)
        return quat_normalize(q_l), t_l, fe.view(B, H, W, -1), logits.view(B, H, W, -1), m
