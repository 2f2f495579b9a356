"""Point Swin Transformer on the projected token grid (spec section 2).

Building blocks, timm-style: each is a small nn.Module with its shape contract in the
docstring; window partition / reverse are plain helpers.

Masking rule used throughout: a token is *valid* when its patch holds at least one point.
Attention adds the projection mask (0 valid, MASK_NEG invalid) on the keys; a window with no
valid key outputs zero, so the residual passes its input through unchanged. Features of
invalid tokens are zeroed before they are grouped (patch merging), so nothing an invalid
token holds can reach a valid token.

Cylinder wrap-around: the grid's width covers 360 deg of azimuth, so the last column is the
neighbour of the first. Shifted windows along the width therefore wrap with ``torch.roll``
and need no region mask there (``wrap_width=True``); along the height (no wrap) the usual
Swin region mask keeps rolled-in rows apart.
"""
from __future__ import annotations

from typing import Optional, Tuple

import torch
import torch.nn as nn
import torch.nn.functional as F

from .projection import MASK_NEG, mask_value


def window_partition(x: torch.Tensor, wh: int, ww: int) -> torch.Tensor:
    """(B, H, W, C) -> (B * nW, wh * ww, C) with nW = (H / wh) * (W / ww)."""
    B, H, W, C = x.shape
    x = x.view(B, H // wh, wh, W // ww, ww, C)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(-1, wh * ww, C)


def window_reverse(w: torch.Tensor, wh: int, ww: int, H: int, W: int) -> torch.Tensor:
    """(B * nW, wh * ww, C) -> (B, H, W, C); inverse of window_partition."""
    C = w.shape[-1]
    B = w.shape[0] // ((H // wh) * (W // ww))
    x = w.view(B, H // wh, W // ww, wh, ww, C)
    return x.permute(0, 1, 3, 2, 4, 5).reshape(B, H, W, C)


def relative_position_index(wh: int, ww: int) -> torch.Tensor:
    """(wh*ww, wh*ww) long index into a ((2wh-1)(2ww-1)) relative position bias table."""
    coords = torch.stack(torch.meshgrid(torch.arange(wh), torch.arange(ww), indexing="ij")).flatten(1)
    rel = coords[:, :, None] - coords[:, None, :]
    rel = rel.permute(1, 2, 0).contiguous()
    rel[:, :, 0] += wh - 1
    rel[:, :, 1] += ww - 1
    return rel[:, :, 0] * (2 * ww - 1) + rel[:, :, 1]


def shifted_region_mask(H: int, W: int, wh: int, ww: int, sh: int, sw: int,
                        wrap_width: bool, device=None) -> Optional[torch.Tensor]:
    """Swin's region mask for a cyclic shift of (sh, sw): (nW, N, N) of 0 / MASK_NEG, or None.

    Along the width the cylinder really wraps, so with ``wrap_width`` no mask is needed there.
    """
    need_h = sh > 0
    need_w = sw > 0 and not wrap_width
    if not (need_h or need_w):
        return None
    img = torch.zeros(1, H, W, 1, device=device)
    h_slices = ((0, H - wh), (H - wh, H - sh), (H - sh, H)) if need_h else ((0, H),)
    w_slices = ((0, W - ww), (W - ww, W - sw), (W - sw, W)) if need_w else ((0, W),)
    cnt = 0
    for h0, h1 in h_slices:
        for w0, w1 in w_slices:
            img[:, h0:h1, w0:w1, :] = cnt
            cnt += 1
    win = window_partition(img, wh, ww).squeeze(-1)  # (nW, N)
    diff = win[:, None, :] - win[:, :, None]
    return torch.where(diff != 0, torch.full_like(diff, MASK_NEG), torch.zeros_like(diff))


class Mlp(nn.Module):
    """Linear -> GELU -> Linear. (..., C) -> (..., C_out)."""

    def __init__(self, dim: int, hidden: int, out: Optional[int] = None):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, out or dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class WindowAttention(nn.Module):
    """Multi-head attention inside windows, with relative position bias and key masks.

    Queries may come from one grid and keys/values from another (cross-attention in BAT).
    """

    def __init__(self, dim: int, heads: int, window: Tuple[int, int], qkv_bias: bool = True,
                 rel_pos_bias: bool = True):
        super().__init__()
        if dim % heads:
            raise ValueError(f"dim {dim} not divisible by heads {heads}")
        self.dim, self.heads, self.window = dim, heads, window
        self.q = nn.Linear(dim, dim, bias=qkv_bias)
        self.kv = nn.Linear(dim, 2 * dim, bias=qkv_bias)
        self.proj = nn.Linear(dim, dim)
        wh, ww = window
        self.rel_pos_bias = rel_pos_bias
        if rel_pos_bias:
            self.bias_table = nn.Parameter(torch.zeros((2 * wh - 1) * (2 * ww - 1), heads))
            nn.init.trunc_normal_(self.bias_table, std=0.02)
            self.register_buffer("bias_index", relative_position_index(wh, ww), persistent=False)

    def forward(self, xq: torch.Tensor, xkv: torch.Tensor, key_valid: torch.Tensor,
                region_mask: Optional[torch.Tensor] = None) -> torch.Tensor:
        """
        Args:
            xq: (Bw, N, C) query tokens of each window (Bw = B * nW).
            xkv: (Bw, N, C) key / value tokens of the same windows.
            key_valid: (Bw, N) bool, validity of the keys (projection mask).
            region_mask: optional (nW, N, N) shifted-window mask (0 / MASK_NEG).
        Returns:
            (Bw, N, C); zero for windows without a valid key.
        """
        Bw, N, C = xq.shape
        h = self.heads
        q = self.q(xq).view(Bw, N, h, C // h).transpose(1, 2)
        k, v = self.kv(xkv).view(Bw, N, 2, h, C // h).permute(2, 0, 3, 1, 4)
        neg = mask_value(q.dtype)
        mask = torch.where(key_valid, 0.0, neg).to(q.dtype)[:, None, None, :]  # (Bw,1,1,N)
        if self.rel_pos_bias:
            bias = self.bias_table[self.bias_index.view(-1)].view(N, N, h).permute(2, 0, 1)
            mask = mask + bias.unsqueeze(0).to(q.dtype)  # (Bw, h, N, N)
        if region_mask is not None:
            nW = region_mask.shape[0]
            region = region_mask.clamp_min(neg).to(q.dtype)
            mask = (mask.expand(Bw, -1, N, N).reshape(Bw // nW, nW, -1, N, N)
                    + region[None, :, None]).view(Bw, -1, N, N)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        out = out.transpose(1, 2).reshape(Bw, N, C)
        out = self.proj(out)
        any_key = key_valid.any(-1).to(out.dtype)[:, None, None]
        return out * any_key


class SwinBlock(nn.Module):
    """Pre-norm (shifted-)window transformer block on a token grid.

    x = x + W-MSA(LN(x)); x = x + MLP(LN(x)); with ``shift`` > 0 the windows are cyclically
    shifted first (SW-MSA). With ``context`` given, attention is cross-attention: queries from
    x, keys / values from the context grid at the same windows (BAT's rough association).
    """

    def __init__(self, *, dim: int, heads: int, grid: Tuple[int, int], window: Tuple[int, int],
                 shift: Tuple[int, int], mlp_ratio: float = 4.0, qkv_bias: bool = True,
                 wrap_width: bool = True):
        super().__init__()
        H, W = grid
        wh, ww = min(window[0], H), min(window[1], W)
        if H % wh or W % ww:
            raise ValueError(f"grid {grid} not divisible by window {(wh, ww)}")
        # shift only along dimensions larger than the window
        sh = shift[0] if H > wh else 0
        sw = shift[1] if W > ww else 0
        self.grid, self.window, self.shift, self.wrap_width = (H, W), (wh, ww), (sh, sw), wrap_width
        self.norm1 = nn.LayerNorm(dim)
        self.attn = WindowAttention(dim, heads, (wh, ww), qkv_bias=qkv_bias)
        self.norm2 = nn.LayerNorm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))
        rm = shifted_region_mask(H, W, wh, ww, sh, sw, wrap_width)
        self.register_buffer("region_mask", rm, persistent=False)

    def forward(self, x: torch.Tensor, valid: torch.Tensor, context: Optional[torch.Tensor] = None,
                context_valid: Optional[torch.Tensor] = None) -> torch.Tensor:
        """
        Args:
            x: (B, H, W, C) tokens; valid: (B, H, W) bool.
            context: optional (B, H, W, C) key/value tokens (cross-attention) with
                context_valid (B, H, W) bool.
        Returns:
            (B, H, W, C).
        """
        B, H, W, C = x.shape
        wh, ww = self.window
        sh, sw = self.shift
        cross = context is not None
        kv = context if cross else x
        kv_valid = context_valid if cross else valid
        q_in = self.norm1(x)
        kv_in = self.norm1(kv) if cross else q_in
        if sh or sw:
            q_in = torch.roll(q_in, (-sh, -sw), (1, 2))
            kv_in = torch.roll(kv_in, (-sh, -sw), (1, 2)) if cross else q_in
            kv_valid = torch.roll(kv_valid, (-sh, -sw), (1, 2))
        qw = window_partition(q_in, wh, ww)
        kvw = window_partition(kv_in, wh, ww) if cross else qw
        vw = window_partition(kv_valid.unsqueeze(-1), wh, ww).squeeze(-1)
        a = self.attn(qw, kvw, vw, self.region_mask)
        a = window_reverse(a, wh, ww, H, W)
        if sh or sw:
            a = torch.roll(a, (sh, sw), (1, 2))
        x = x + a
        return x + self.mlp(self.norm2(x))


class PatchEmbed(nn.Module):
    """Range image -> token grid: linear projection of each (ph x pw x 3) patch (paper).

    Token xyz is the mean of the patch's valid pixels (``token_xyz='mean'``) or the top-left
    pixel (``'top_left'``, the authors' release); a token is valid if any pixel is.
    """

    def __init__(self, patch: Tuple[int, int], dim: int, xyz_scale: float, token_xyz: str = "mean"):
        super().__init__()
        if token_xyz not in ("mean", "top_left"):
            raise ValueError(f"token_xyz must be 'mean' or 'top_left', got {token_xyz!r}")
        self.patch, self.xyz_scale, self.token_xyz = patch, xyz_scale, token_xyz
        self.proj = nn.Linear(patch[0] * patch[1] * 3, dim)
        self.norm = nn.LayerNorm(dim)

    def forward(self, image: torch.Tensor, pix_valid: torch.Tensor
                ) -> Tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """
        Args:
            image: (B, H, W, 3) raw xyz; pix_valid: (B, H, W) bool.
        Returns:
            tokens (B, Ht, Wt, C), token xyz (B, Ht, Wt, 3), token valid (B, Ht, Wt) bool.
        """
        B, H, W, _ = image.shape
        ph, pw = self.patch
        Ht, Wt = H // ph, W // pw
        patches = image.view(B, Ht, ph, Wt, pw, 3).permute(0, 1, 3, 2, 4, 5).reshape(B, Ht, Wt, ph * pw, 3)
        if self.token_xyz == "mean":
            xyz, valid = patch_mean(image, pix_valid, ph, pw)
        else:
            valid = pix_valid.view(B, Ht, ph, Wt, pw).any(4).any(2)
            xyz = patches[..., 0, :]
        tokens = self.norm(self.proj(patches.reshape(B, Ht, Wt, -1) * self.xyz_scale))
        return tokens * valid.unsqueeze(-1), xyz, valid


def group_tokens(x: torch.Tensor, fh: int, fw: int) -> torch.Tensor:
    """(B, H, W, C) -> (B, H/fh, W/fw, fh*fw, C): the children of each coarser token."""
    B, H, W, C = x.shape
    return x.view(B, H // fh, fh, W // fw, fw, C).permute(0, 1, 3, 2, 4, 5).reshape(
        B, H // fh, W // fw, fh * fw, C)


def patch_mean(xyz: torch.Tensor, valid: torch.Tensor, fh: int, fw: int
               ) -> Tuple[torch.Tensor, torch.Tensor]:
    """Mean xyz of the valid cells of each (fh x fw) patch, and whether it has any.

    (B, H, W, 3), (B, H, W) bool -> (B, H/fh, W/fw, 3), (B, H/fh, W/fw) bool. The patch sums
    are a matmul with a ones vector: compiled (AOTInductor) a reduction or pooling over the
    regrouped patch cells opened one OpenMP region per output token (4.8 ms for the KITTI
    grid on 2 cores, 0.3 ms this way; eager 0.5 ms either way).
    """
    B, H, W, _ = xyz.shape
    v = valid.unsqueeze(-1).to(xyz.dtype)
    both = torch.cat((xyz * v, v), -1)                                  # (B, H, W, 4)
    cells = both.view(B, H // fh, fh, W // fw, fw, 4).permute(0, 1, 3, 5, 2, 4).reshape(-1, fh * fw)
    s = (cells @ torch.ones(fh * fw, 1, dtype=xyz.dtype, device=xyz.device)).view(
        B, H // fh, W // fw, 4)
    n = s[..., 3]
    return s[..., :3] / n.clamp_min(1).unsqueeze(-1), n > 0


class PatchMerging(nn.Module):
    """Concatenate (fh x fw) neighbours, Linear to out_dim, LayerNorm (spec order).

    Invalid tokens' features are zeroed first, so they cannot leak into valid merged tokens.
    """

    def __init__(self, dim: int, out_dim: int, factor: Tuple[int, int]):
        super().__init__()
        self.factor = factor
        self.reduction = nn.Linear(factor[0] * factor[1] * dim, out_dim, bias=False)
        self.norm = nn.LayerNorm(out_dim)

    def forward(self, x: torch.Tensor, xyz: torch.Tensor, valid: torch.Tensor):
        """(B,H,W,C),(B,H,W,3),(B,H,W) -> (B,H',W',C'),(B,H',W',3),(B,H',W')."""
        fh, fw = self.factor
        x = x * valid.unsqueeze(-1)
        g = group_tokens(x, fh, fw)
        out = self.norm(self.reduction(g.flatten(-2)))
        xyz2, valid2 = patch_mean(xyz, valid, fh, fw)
        return out * valid2.unsqueeze(-1), xyz2, valid2


def swin_blocks(depth: int, *, shift: Tuple[int, int], **block) -> nn.ModuleList:
    """``depth`` SwinBlocks alternating unshifted (W-MSA) and ``shift``-ed (SW-MSA) windows;
    ``block``: the other SwinBlock arguments, by keyword."""
    return nn.ModuleList(SwinBlock(shift=shift if i % 2 else (0, 0), **block)
                         for i in range(depth))


class SwinStage(nn.Module):
    """``depth`` Swin blocks alternating W-MSA and SW-MSA on one grid. (B,H,W,C) -> same."""

    def __init__(self, *, dim: int, depth: int, heads: int, grid: Tuple[int, int],
                 window: Tuple[int, int], shift: Tuple[int, int], mlp_ratio: float,
                 qkv_bias: bool, wrap_width: bool):
        super().__init__()
        self.blocks = swin_blocks(depth, dim=dim, heads=heads, grid=grid, window=window,
                                  shift=shift, mlp_ratio=mlp_ratio, qkv_bias=qkv_bias,
                                  wrap_width=wrap_width)

    def forward(self, x: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        for blk in self.blocks:
            x = blk(x, valid)
        return x * valid.unsqueeze(-1)
