"""Training configuration: ``TrainConfig`` (every option, one place that validates it),
``TrainError`` and ``TrainResult``."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple, Union

from .. import protocol
from ..model.regformer import RegFormerConfig
from ..protocol import PAPER_AUGMENTATION, PAPER_GAP, Augmentation, OptimConfig, SensorConfig

_OPT = OptimConfig()

class TrainError(RuntimeError):
    """Bad training input (data, checkpoint, options) or a diverged run; one-line message."""


@dataclass
class TrainConfig:
    """Every option of a training run (defaults: the paper's recipe, protocol.OptimConfig).

    Model: a fresh network uses ``model_config`` (default ``RegFormerConfig()``) with the
    ``sensor`` / ``dropout`` overrides; ``init`` starts from a weight file's network (same
    overrides); ``resume`` takes the checkpoint's network (overrides must agree).

    Flat on purpose: each field is a ``regformer train`` flag of the same name
    (``lr_step_epochs`` is ``--lr-step-epochs``; the exceptions are noted beside them) and is
    recorded under that name in every checkpoint's ``train_config``, so a run's flags, its
    checkpoint and this class use one set of names. The fields are grouped as the CLI's
    ``--help`` groups them; ``validate`` is the one place that checks them.
    """

    root: str
    out: str
    # ---- data (the CLI's "data" group)
    train_seqs: Sequence[str] = protocol.KITTI_TRAIN_SEQS
    val_seqs: Sequence[str] = protocol.KITTI_VAL_SEQS
    gaps: Sequence[int] = (PAPER_GAP,)
    val_gaps: Sequence[int] = (PAPER_GAP,)
    augment: bool = True                         # --no-augment: False
    augmentation: Augmentation = PAPER_AUGMENTATION   # --aug-yaw / --aug-tilt, when augment
    #: --heading: "auto" turns each sequence so that it drives along +x, measured from its
    #: poses (as the node turns the network's input; data.dataset), "off", or degrees
    heading: Union[str, float] = "auto"
    workers: int = 2
    project_in_workers: bool = True              # --project-on-device: False
    pseudo_labels: bool = False                  # train sequences without poses on the
    teacher: Optional[str] = None                # pipeline's verified poses (teacher: these
                                                 # weights; default: init, else the shipped)
    # ---- model ("model": a fresh network or --init; a resumed run keeps its checkpoint's)
    sensor: Optional[SensorConfig] = None        # --sensor / --beams / --columns / --fov-*
    #: True (default): ``sensor`` is the network image itself (``--beams`` / ``--columns``);
    #: False: it is the LiDAR of the data, seen in the network's image size over its FOV
    #: (protocol.network_geometry; the size of --init's weights, else the default) as the
    #: node sees it (``regformer train --sensor NAME``)
    sensor_exact: bool = True
    #: the LiDAR of each sequence, where a root mixes sensors (``--sensor auto`` detects one
    #: per sequence): each is seen in the network's image size over its own FOV, as the node
    #: sees it; sequences not named here use ``sensor``. Needs ``sensor_exact`` False and
    #: the projection in the workers
    seq_sensors: Optional[Dict[str, SensorConfig]] = None
    dropout: Optional[float] = None
    pose_solver: Optional[str] = None            # override RegFormerConfig.pose_solver
    corr_loss_weight: Optional[float] = None     # --corr-loss: RegFormerConfig.corr_loss_weight
    init: Optional[str] = None                   # weight file to start from
    #: --l2sp W: L2-SP, a penalty W * sum((theta - theta_init)^2) over the network's
    #: parameters toward --init's weights (Li et al. 2018), against forgetting when
    #: fine-tuning; 0 = off
    l2sp: float = 0.0
    #: --distill W: distillation from --init's network (a frozen copy, eval mode) on the
    #: labelled pairs of each batch (the sequences with poses, not the pseudo-labelled ones):
    #: W * sum_l w_l (|t_l - t_l^init|_1 + |q_l - q_l^init|) over the pose levels (the
    #: loss's level weights), Learning without Forgetting's output matching; 0 = off
    distill: float = 0.0
    model_config: Optional[RegFormerConfig] = None   # library only: a whole network config
    # ---- optimisation ("optimisation"; defaults: the authors', protocol.OptimConfig)
    epochs: int = _OPT.epochs
    max_steps: Optional[int] = None
    batch_size: int = _OPT.batch_size            # per process
    lr: float = _OPT.lr
    betas: Tuple[float, float] = _OPT.betas
    weight_decay: float = _OPT.weight_decay
    lr_decay: float = _OPT.lr_decay
    lr_step_epochs: float = _OPT.lr_decay_epochs
    lr_floor: float = _OPT.lr_floor
    warmup_steps: int = 0
    clip_grad: float = 10.0                      # max gradient norm; 0 = no clipping
    seed: int = 0
    # ---- run ("run")
    resume: Optional[str] = None                 # checkpoint path or 'auto' (OUT/last.pt)
    device: str = "cpu"
    amp: bool = False
    amp_dtype: str = "auto"                      # 'auto' (bf16 if supported), 'bf16', 'fp16'
    threads: Optional[int] = None
    val_every: Optional[int] = None              # steps; None = at the end of every epoch
    val_pairs: Optional[int] = 200               # evenly spaced subset; None = all
    save_every: int = 200                        # steps
    log_every: int = 10                          # steps
    time_limit_s: Optional[float] = None         # --time-limit: stop (and save) after this
    progress: bool = True                        # --quiet: False

    def validate(self) -> None:
        checks = [
            (self.epochs >= 1, f"epochs must be >= 1, got {self.epochs}"),
            (self.max_steps is None or self.max_steps >= 1,
             f"max_steps must be >= 1, got {self.max_steps}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.lr > 0, f"lr must be positive, got {self.lr}"),
            (self.l2sp >= 0, f"l2sp must be >= 0, got {self.l2sp}"),
            (self.l2sp == 0 or self.init is not None, "--l2sp needs --init (its anchor)"),
            (self.distill >= 0, f"distill must be >= 0, got {self.distill}"),
            (self.distill == 0 or self.init is not None, "--distill needs --init (its teacher)"),
            (0 < self.lr_decay <= 1, f"lr_decay must be in (0, 1], got {self.lr_decay}"),
            (self.lr_step_epochs > 0, f"lr_step_epochs must be positive, got {self.lr_step_epochs}"),
            (self.lr_floor >= 0, f"lr_floor must be >= 0, got {self.lr_floor}"),
            (self.warmup_steps >= 0, "warmup_steps must be >= 0"),
            (self.clip_grad >= 0, f"clip_grad must be >= 0, got {self.clip_grad}"),
            (self.val_every is None or self.val_every >= 1, "val_every must be >= 1"),
            (self.val_pairs is None or self.val_pairs >= 1, "val_pairs must be >= 1"),
            (self.save_every >= 1, "save_every must be >= 1"),
            (self.log_every >= 1, "log_every must be >= 1"),
            (self.workers >= 0, "workers must be >= 0"),
            (self.amp_dtype in ("auto", "bf16", "fp16"),
             f"amp_dtype must be auto, bf16 or fp16, got {self.amp_dtype!r}"),
            (self.threads is None or self.threads >= 1, "threads must be >= 1"),
            (self.time_limit_s is None or self.time_limit_s > 0, "time_limit_s must be > 0"),
            (self.dropout is None or 0 <= self.dropout < 1, "dropout must be in [0, 1)"),
            (len(self.train_seqs) > 0, "no training sequences"),
        ]
        for ok, msg in checks:
            if not ok:
                raise TrainError(msg)


@dataclass
class TrainResult:
    """What a call to ``train`` did.

    Attributes:
        step, epoch: global optimiser step and epoch reached.
        history: one dict per step run in this call: step, loss (this rank's batch) and the
            per-level terms of RegFormerLoss.
        validations: one dict per validation (step, level 3 / level 0 summaries' scalars).
        last, best: checkpoint paths (rank 0; None where not written).
        stopped: 'max_steps', 'epochs', 'time_limit' or 'signal'.
        wall_time_s: training wall time, summed over resumed sessions.
    """

    step: int
    epoch: int
    history: List[Dict[str, float]] = field(default_factory=list)
    validations: List[Dict[str, float]] = field(default_factory=list)
    last: Optional[Path] = None
    best: Optional[Path] = None
    stopped: str = ""
    wall_time_s: float = 0.0
