"""RegFormer assembly and its config dataclass (paper defaults).

Data flow for a batch of pairs (spec "Data flow"): source S, target T ->
projection + mask -> shared Point Swin encoder (4 stages) -> BAT on stage 3 -> pose head
(q3, t3) -> refinement at stages 2, 1, 0 -> (q0, t0), the transform that maps source points
into the target frame (p_t = R p_s + t).
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional, Tuple

import torch
import torch.nn as nn

from .quaternion import qt_to_matrix
from ..protocol import SENSOR_PRESETS, SensorConfig
from .bat import AllToAllGather, CrossAssociation, neighbourhood_mean
from .head import PoseHead, RefineLevel, procrustes_step
from .projection import project
from .swin import PatchEmbed, PatchMerging, SwinStage


@dataclass
class RegFormerConfig:
    """Every hyper-parameter of the network; defaults are the paper's / authors' values.

    Stage grids for KITTI (64 x 1792, patch 4 x 8): 16x224, 8x112, 4x56, 4x28.
    """

    sensor: SensorConfig = field(default_factory=lambda: SENSOR_PRESETS["kitti"])
    patch: Tuple[int, int] = (4, 8)
    token_xyz: str = "mean"                       # 'mean' or 'top_left' (authors)
    dims: Tuple[int, ...] = (16, 32, 64, 128)
    depths: Tuple[int, ...] = (2, 2, 6, 2)
    heads: Tuple[int, ...] = (2, 4, 8, 16)
    merge: Tuple[Tuple[int, int], ...] = ((2, 2), (2, 2), (1, 2))  # into stages 1, 2, 3
    window: Tuple[int, int] = (4, 4)
    shift: Tuple[int, int] = (2, 2)
    mlp_ratio: float = 4.0
    qkv_bias: bool = True
    wrap_width: bool = True                       # the cylinder wraps: shifted windows roll
    xyz_scale: float = 0.05                       # metres -> network input units
    bat_depth: int = 2
    bat_window: Optional[Tuple[int, int]] = (4, 14)  # None = global cross-attention
    gather_k: Optional[int] = None                # None = all-to-all (paper); 16 = authors
    gather_mlp: Tuple[int, int, int] = (256, 128, 64)
    head_hidden: Tuple[int, ...] = (128,)         # 192 -> 128 -> 64
    head_fc: int = 256
    dropout: float = 0.5
    refine_windows: Tuple[Tuple[int, int], ...] = ((5, 15), (7, 25), (11, 41))  # stages 2, 1, 0
    refine_k: int = 6
    pose_solver: str = "regress"                  # 'procrustes': soft matches + Horn alignment
                                                  # at every level, then the head's residual
    corr_loss_weight: float = 0.0                 # auxiliary correspondence loss (metres, L1)
    refine_fe_dims: Tuple[int, ...] = (64, 64, 64)  # stages 2, 1, 0
    loss_weights: Tuple[float, ...] = (1.6, 0.8, 0.4, 0.2)  # levels 3, 2, 1, 0
    k_t_init: float = 0.0
    k_r_init: float = -2.5

    def __post_init__(self):
        if isinstance(self.sensor, dict):
            self.sensor = SensorConfig(**self.sensor)
        for name in ("patch", "dims", "depths", "heads", "window", "shift", "gather_mlp",
                     "head_hidden", "refine_fe_dims", "loss_weights"):
            setattr(self, name, tuple(getattr(self, name)))
        self.merge = tuple(tuple(m) for m in self.merge)
        self.refine_windows = tuple(tuple(w) for w in self.refine_windows)
        if self.bat_window is not None:
            self.bat_window = tuple(self.bat_window)
        self.validate()

    # -- derived geometry ---------------------------------------------------------------------
    def strides(self) -> List[Tuple[int, int]]:
        """Pixel stride (rows, cols) of each stage's token grid."""
        s = [tuple(self.patch)]
        for fh, fw in self.merge:
            s.append((s[-1][0] * fh, s[-1][1] * fw))
        return s

    def grids(self) -> List[Tuple[int, int]]:
        """Token grid (H, W) of each stage."""
        return [(self.sensor.height // sh, self.sensor.width // sw) for sh, sw in self.strides()]

    def validate(self) -> None:
        n = len(self.dims)
        if not (len(self.depths) == len(self.heads) == n == len(self.merge) + 1 == 4):
            raise ValueError("RegFormer has 4 stages: dims, depths, heads need 4 entries, merge 3")
        if len(self.refine_windows) != 3 or len(self.refine_fe_dims) != 3:
            raise ValueError("refinement has 3 levels (stages 2, 1, 0)")
        if self.pose_solver not in ("regress", "procrustes"):
            raise ValueError(f"pose_solver must be 'regress' or 'procrustes', not {self.pose_solver!r}")
        if self.corr_loss_weight < 0 or (self.corr_loss_weight > 0 and self.pose_solver != "procrustes"):
            raise ValueError("corr_loss_weight must be >= 0, and > 0 only with pose_solver='procrustes' "
                             "(the correspondences it supervises)")
        sh, sw = self.strides()[-1]
        H, W = self.sensor.height, self.sensor.width
        if H % sh or W % sw:
            raise ValueError(
                f"sensor image {H} x {W} must be divisible by the coarsest stride {sh} x {sw}")

    # -- (de)serialisation --------------------------------------------------------------------
    def to_dict(self) -> Dict[str, Any]:
        d = dataclasses.asdict(self)
        d["sensor"] = dataclasses.asdict(self.sensor)
        return d

    @classmethod
    def from_dict(cls, d: Dict[str, Any]) -> "RegFormerConfig":
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(d) - known
        if unknown:
            raise ValueError(f"unknown RegFormerConfig keys: {sorted(unknown)}")
        return cls(**d)


@dataclass
class RegFormerOutput:
    """Network output for a batch of pairs.

    Attributes:
        quats: [q3, q2, q1, q0], each (B, 4) unit quaternion (w, x, y, z).
        trans: [t3, t2, t1, t0], each (B, 3) metres.
        transform: (B, 4, 4) finest estimate T_ts (source -> target).
        matches: with ``pose_solver="procrustes"``, per level (3, 2, 1, 0) the soft correspondences
            (source xyz (B, N, 3), matched target xyz (B, N, 3), has_match (B, N) bool).
    """

    quats: List[torch.Tensor]
    trans: List[torch.Tensor]
    matches: List[Tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = field(default_factory=list)

    @property
    def transform(self) -> torch.Tensor:
        return qt_to_matrix(self.quats[-1], self.trans[-1])

    def level_transforms(self) -> List[torch.Tensor]:
        """(B, 4, 4) estimates of levels 3, 2, 1, 0."""
        return [qt_to_matrix(q, t) for q, t in zip(self.quats, self.trans)]


class Encoder(nn.Module):
    """Patch embedding + 4 Swin stages with patch merging (shared by source and target)."""

    def __init__(self, cfg: RegFormerConfig):
        super().__init__()
        grids = cfg.grids()
        self.embed = PatchEmbed(cfg.patch, cfg.dims[0], cfg.xyz_scale, cfg.token_xyz)
        self.stages = nn.ModuleList()
        self.merges = nn.ModuleList()
        for i in range(4):
            if i > 0:
                self.merges.append(PatchMerging(cfg.dims[i - 1], cfg.dims[i], cfg.merge[i - 1]))
            self.stages.append(SwinStage(
                dim=cfg.dims[i], depth=cfg.depths[i], heads=cfg.heads[i], grid=grids[i],
                window=cfg.window, shift=cfg.shift, mlp_ratio=cfg.mlp_ratio,
                qkv_bias=cfg.qkv_bias, wrap_width=cfg.wrap_width))

    def forward(self, image: torch.Tensor, mask: torch.Tensor):
        """image (B, H, W, 3), mask (B, H, W) -> list of 4 (feat (B,h,w,C), xyz (B,h,w,3), valid)."""
        x, xyz, valid = self.embed(image, mask == 0)
        out = []
        for i, stage in enumerate(self.stages):
            if i > 0:
                x, xyz, valid = self.merges[i - 1](x, xyz, valid)
            x = stage(x, valid)
            out.append((x, xyz, valid))
        return out


class RegFormer(nn.Module):
    """The RegFormer network. See the module docstring for the data flow."""

    def __init__(self, cfg: Optional[RegFormerConfig] = None):
        super().__init__()
        self.cfg = cfg = cfg or RegFormerConfig()
        grids, strides = cfg.grids(), cfg.strides()
        self.encoder = Encoder(cfg)
        c3 = cfg.dims[3]
        self.bat = CrossAssociation(dim=c3, heads=cfg.heads[3], grid=grids[3],
                                    window=cfg.bat_window, depth=cfg.bat_depth,
                                    mlp_ratio=cfg.mlp_ratio, qkv_bias=cfg.qkv_bias,
                                    wrap_width=cfg.wrap_width)
        procrustes = cfg.pose_solver == "procrustes"
        self.gather = AllToAllGather(c3, cfg.gather_mlp, cfg.xyz_scale, cfg.gather_k, procrustes)
        fe3 = self.gather.out_dim
        self.head = PoseHead(fe_dim=fe3, feat_dim=c3, hidden=cfg.head_hidden, fc_dim=cfg.head_fc,
                             dropout=cfg.dropout)
        # per-token alignment weights (softmax over tokens: no bias)
        self.confidence = nn.Linear(fe3, 1, bias=False) if procrustes else None
        self.refine = nn.ModuleList()
        coarse = fe3
        for j, stage in enumerate((2, 1, 0)):
            fe = cfg.refine_fe_dims[j]
            self.refine.append(RefineLevel(
                dim=cfg.dims[stage], coarse_fe_dim=coarse, fe_dim=fe, factor=cfg.merge[stage],
                stride=strides[stage], window=cfg.refine_windows[j], k=cfg.refine_k,
                xyz_scale=cfg.xyz_scale, head_hidden=cfg.head_hidden, fc_dim=cfg.head_fc,
                dropout=cfg.dropout, sensor=cfg.sensor, procrustes=procrustes))
            coarse = fe

    def forward(self, source: torch.Tensor, target: torch.Tensor,
                source_valid: Optional[torch.Tensor] = None,
                target_valid: Optional[torch.Tensor] = None) -> RegFormerOutput:
        """
        Args:
            source: (B, N, 3+) source points; target: (B, M, 3+) target points (padding rows
                all-zero or marked False in the optional (B, N) / (B, M) valid masks).
        Returns:
            RegFormerOutput with the per-level estimates of T_ts (source -> target).
        """
        img_s, m_s = project(source, self.cfg.sensor, source_valid)
        img_t, m_t = project(target, self.cfg.sensor, target_valid)
        return self.forward_images(img_s, m_s, img_t, m_t)

    def forward_images(self, img_s, m_s, img_t, m_t) -> RegFormerOutput:
        """Same as forward, from projected images (B, H, W, 3) and masks (B, H, W)."""
        B = img_s.shape[0]
        feats = self.encoder(torch.cat((img_s, img_t)), torch.cat((m_s, m_t)))
        src = [tuple(t[:B] for t in f) for f in feats]
        tgt = [tuple(t[B:] for t in f) for f in feats]
        return self.forward_features(src, tgt)

    def encode(self, points: torch.Tensor, valid: Optional[torch.Tensor] = None):
        """Project and encode scans on their own (for caching a scan's encoding).

        Args: points (B, N, 3+), valid optional (B, N) bool.
        Returns: list of 4 stages of (feat (B,h,w,C), xyz (B,h,w,3), valid (B,h,w)).
        """
        img, mask = project(points, self.cfg.sensor, valid)
        return self.encoder(img, mask)

    def forward_features(self, src, tgt) -> RegFormerOutput:
        """BAT, pose head and refinement from encoder outputs (see ``encode``) of both scans."""
        fs, xs, vs = src[3]
        ft, xt, vt = tgt[3]
        B = fs.shape[0]
        cs, ct = self.bat(fs, vs, ft, vt)
        ns, nt = neighbourhood_mean(cs, vs), neighbourhood_mean(ct, vt)
        H3, W3 = vs.shape[1:]
        fl = lambda t: t.reshape(B, H3 * W3, -1)  # noqa: E731
        fe, m3 = self.gather(fl(cs), fl(xs), vs.view(B, -1), fl(ns), fl(ct), fl(xt), vt.view(B, -1), fl(nt))
        q, t, logits = self.head(fe, fl(fs), vs.view(B, -1))
        matches = []
        if m3 is not None:                                   # the Procrustes pose solver
            q, t = procrustes_step(q, t, *m3, self.confidence(fe))
            matches.append(m3)
        quats, trans = [q], [t]
        fe_g, w_g = fe.view(B, H3, W3, -1), logits.view(B, H3, W3, -1)
        for level, stage in zip(self.refine, (2, 1, 0)):
            q, t, fe_g, w_g, m = level(q, t, src[stage], tgt[stage], fe_g, w_g)
            quats.append(q)
            trans.append(t)
            if m is not None:
                matches.append(m)
        return RegFormerOutput(quats, trans, matches)

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
