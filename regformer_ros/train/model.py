"""The network and loss of a run: config overrides, fresh / ``init`` / resumed models, the
step module that DDP wraps, and the forward pass on a batch of points or images."""
from __future__ import annotations

import dataclasses
import logging
from contextlib import nullcontext
from typing import Any, Callable, Dict, Optional, Tuple

import torch
import torch.nn as nn

from ..model.loss import RegFormerLoss, pose_errors
from ..model.quaternion import quat_normalize
from ..model.regformer import RegFormer, RegFormerConfig, RegFormerOutput
from ..protocol import SensorConfig, network_geometry
from ..registration.registrar import DEFAULT_WEIGHTS, WeightsError, build_model, read_weights
from .config import TrainConfig, TrainError

log = logging.getLogger("regformer_ros.train")

class TrainStep(nn.Module):
    """Network + loss as one module (what DistributedDataParallel wraps).

    ``forward(batch)`` -> (total loss, per-level stats dict, RegFormerOutput). The network
    runs under ``autocast`` when given; the loss is computed in fp32.
    """

    def __init__(self, model: RegFormer, loss: RegFormerLoss,
                 autocast: Callable[[], Any] = nullcontext):
        super().__init__()
        self.model = model
        self.loss = loss
        self.autocast = autocast

    def forward(self, batch: Dict[str, torch.Tensor]):
        with self.autocast():
            out = run_model(self.model, batch)
        quats = [q.float() for q in out.quats]
        trans = [t.float() for t in out.trans]
        matches = [tuple(m.float() if m.is_floating_point() else m for m in lv) for lv in out.matches]
        total, stats = self.loss(quats, trans, batch["q"], batch["t"], matches)
        return total, stats, RegFormerOutput(quats, trans)


def run_model(model: RegFormer, batch: Dict[str, torch.Tensor]) -> RegFormerOutput:
    """Forward a collated batch: images (projected in the workers) or padded points."""
    if "img_s" in batch:
        return model.forward_images(batch["img_s"], batch["m_s"], batch["img_t"], batch["m_t"])
    return model(batch["source"], batch["target"], batch["source_valid"], batch["target_valid"])


def batch_subset(batch: Dict[str, Any], idx: torch.Tensor) -> Dict[str, Any]:
    """The items ``idx`` (K,) long of a collated batch: every batch-first tensor sliced,
    ``pairs`` filtered; ``T`` (B, 4, 4) too."""
    out: Dict[str, Any] = {}
    for k, v in batch.items():
        if isinstance(v, torch.Tensor):
            out[k] = v[idx.to(v.device)]
        elif k == "pairs":
            out[k] = [v[i] for i in idx.tolist()]
        else:
            out[k] = v
    return out


def teacher_network(cfg: TrainConfig, model: RegFormer) -> RegFormer:
    """``--init``'s network in ``model``'s config (the run's overrides: image size, solver),
    frozen and in eval mode: the distillation teacher (also after a resume, whose ``model``
    holds the resumed weights)."""
    blob = read_init(cfg)
    try:
        teacher = build_model({"config": model.cfg.to_dict(), "model": blob["model"]},
                              source=str(cfg.init))
    except WeightsError as exc:
        raise TrainError(str(exc)) from None
    teacher.eval()
    for p in teacher.parameters():
        p.requires_grad_(False)
    return teacher


def distill_loss(student: RegFormerOutput, teacher: RegFormerOutput,
                 level_weights) -> torch.Tensor:
    """Output matching against the teacher (Learning without Forgetting) over the pose levels.

    Args:
        student, teacher: per-level ``quats`` (B, 4) and ``trans`` (B, 3), levels 3 .. 0,
            of the same B pairs.
        level_weights: one weight per level (the loss's).
    Returns:
        scalar tensor sum_l w_l (mean_b |t_l - t_l^T|_1 + mean_b |q_l - s q_l^T|_2), the
        quaternions normalised and sign-aligned as in the pose loss.
    """
    total = student.trans[0].new_zeros(())
    for w, q, t, qt, tt in zip(level_weights, student.quats, student.trans, teacher.quats,
                               teacher.trans):
        l_trans, l_rot = pose_errors(q.float(), t.float(), quat_normalize(qt.float()),
                                     tt.float())
        total = total + w * (l_trans + l_rot)
    return total


def network_sensor(cfg: TrainConfig, image: SensorConfig) -> Optional[SensorConfig]:
    """The network image a run asks for, given the image size it starts from (None: keep)."""
    if cfg.sensor is None:
        return None
    return cfg.sensor if cfg.sensor_exact else network_geometry(cfg.sensor, image)


def with_overrides(mc: RegFormerConfig, cfg: TrainConfig) -> RegFormerConfig:
    kw = {}
    if cfg.sensor is not None:
        kw["sensor"] = network_sensor(cfg, mc.sensor)
    if cfg.dropout is not None:
        kw["dropout"] = cfg.dropout
    if cfg.pose_solver is not None:
        kw["pose_solver"] = cfg.pose_solver
    if cfg.corr_loss_weight is not None:
        kw["corr_loss_weight"] = cfg.corr_loss_weight
    try:
        return dataclasses.replace(mc, **kw) if kw else mc
    except ValueError as exc:
        raise TrainError(f"model config: {exc}") from None


def make_loss(mc: RegFormerConfig) -> RegFormerLoss:
    """The loss that goes with a network config (level weights, k_t / k_r, correspondence)."""
    return RegFormerLoss(mc.loss_weights, mc.k_t_init, mc.k_r_init, mc.corr_loss_weight)


def read_init(cfg: TrainConfig) -> Dict[str, Any]:
    """The weight file or checkpoint ``cfg.init`` names ("default": the shipped weights), as
    ``read_weights`` gives it. Raises TrainError for a missing or unusable file."""
    try:
        return read_weights(DEFAULT_WEIGHTS if str(cfg.init) == "default" else cfg.init)
    except WeightsError as exc:
        raise TrainError(str(exc)) from None


def build(cfg: TrainConfig, ckpt: Optional[Dict[str, Any]]) -> Tuple[RegFormer, RegFormerLoss]:
    if ckpt is not None:
        model = build_model(ckpt, source="checkpoint")
        for name, want in (("sensor", network_sensor(cfg, model.cfg.sensor)),
                           ("dropout", cfg.dropout),
                           ("pose_solver", cfg.pose_solver), ("corr_loss_weight", cfg.corr_loss_weight)):
            have = getattr(model.cfg, name)
            if want is not None and want != have:
                raise TrainError(f"--{name} {want} differs from the checkpoint's {have}")
        loss = make_loss(model.cfg)
        loss.load_state_dict(ckpt["loss"])
        return model, loss
    torch.manual_seed(cfg.seed)
    if cfg.init is not None:
        blob = read_init(cfg)
        try:
            base = build_model(blob, source=str(cfg.init))
            mc = with_overrides(base.cfg, cfg)
            model = build_model({"config": mc.to_dict(), "model": blob["model"]},
                                source=str(cfg.init))
        except WeightsError as exc:
            raise TrainError(str(exc)) from None
        loss = make_loss(mc)
        meta = blob.get("meta") or {}
        if isinstance(blob.get("loss"), dict):          # a checkpoint
            loss.load_state_dict(blob["loss"])
        elif "k_t" in meta and "k_r" in meta:            # an exported weight file
            with torch.no_grad():
                loss.k_t.fill_(float(meta["k_t"]))
                loss.k_r.fill_(float(meta["k_r"]))
        return model, loss
    mc = with_overrides(cfg.model_config or RegFormerConfig(), cfg)
    model = RegFormer(mc)
    return model, make_loss(mc)
