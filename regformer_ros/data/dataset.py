"""Training pairs over KITTI-layout sequences, with the paper's source augmentation.

A pair follows the spec's convention: target scan i, source scan j = i + gap, ground truth
``T_ts`` (4 x 4) maps source points into the target frame. Any KITTI-layout root works (real
KITTI odometry or ``regformer simulate`` output); several sequences and several gaps can be
mixed in one data set.

Augmentation (spec section 7): the source scan is rotated by a random R_aug (yaw uniform in
+-yaw_deg, pitch and roll uniform in +-pitch_deg / +-roll_deg, ``protocol.PAPER_AUGMENTATION``
by default). With p_s' = R_aug p_s the ground truth becomes T_ts' = T_ts A^-1, A = [R_aug | 0],
so that T_ts' p_s' = T_ts p_s still lands on the target. R_aug is drawn from a generator
seeded by (seed, epoch, index): reproducible, independent of worker count and order.

Heading (``heading``): each sequence can be turned about z so that its driving direction is
+x, as the network sees scans at run time (``Registrar.set_heading``, ``odometry.heading``):
"auto" measures it from the sequence's poses (its own or the pseudo labels) with the same
estimator; both scans are turned by Rz(-h) and the ground truth conjugated,
``T' = M T M^-1``. A forward-looking LiDAR's sequences are left as they are (deadband).

Items are either raw points (``sensor=None``) or, to keep projection off the training
process, range images projected in the DataLoader workers (``sensor`` given); the model then
runs ``RegFormer.forward_images``. ``collate_pairs`` batches both kinds.
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path
from typing import Dict, List, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch
from torch.utils.data import Dataset

from ..geometry import (euler_to_matrix, invert_transform, make_transform, matrix_to_quat_np,
                        yaw_transform)
from ..protocol import PAPER_AUGMENTATION, PAPER_GAP, Augmentation, SensorConfig
from .kitti import KittiFormatError, KittiSequence

#: (sequence id, target index i, source index j = i + gap)
Pair = Tuple[str, int, int]


class DatasetError(ValueError):
    """The requested data (root, sequences, gaps) cannot form a pair data set."""


def sequence_key(seq) -> str:
    """A sequence name as the data set keys it: digits -> two digits (7 -> "07"), else as given."""
    s = str(seq).strip()
    return f"{int(s):02d}" if s.isdigit() else s


def augmentation_rotation(rng: np.random.Generator, aug: Augmentation) -> np.ndarray:
    """Draw one (3, 3) source rotation: R = Rz(yaw) Ry(pitch) Rx(roll), uniform angles."""
    yaw = np.radians(rng.uniform(-aug.yaw_deg, aug.yaw_deg))
    pitch = np.radians(rng.uniform(-aug.pitch_deg, aug.pitch_deg))
    roll = np.radians(rng.uniform(-aug.roll_deg, aug.roll_deg))
    return euler_to_matrix(roll, pitch, yaw)


class PairDataset(Dataset):
    """Pairs (target i, source i + gap) over one or more KITTI-layout sequences.

    Args:
        root: dataset root (``ROOT/sequences/XX/velodyne``, ``ROOT/poses/XX.txt``).
        seqs: sequence ids (each needs ground-truth poses).
        gaps: one or more frame gaps; the pairs of every gap are concatenated.
        augmentation: source rotation ranges, or None for no augmentation (validation).
        sensor: if given, items carry range images projected with this geometry instead of
            raw points (projection then runs in the DataLoader workers); a dict gives each
            sequence id its own geometry (a root that mixes sensors: every image the same
            size, each over its sensor's FOV).
        seed: augmentation seed.
        max_pairs: keep at most this many pairs, evenly spaced over the list (validation).
        labels: pseudo ground truth (``data.pseudo.PseudoLabels``) by sequence id, for
            sequences without poses; only pairs that rest on accepted steps are kept. A
            sequence's own poses, where present, win.

    Raises:
        DatasetError: missing root or sequence, no poses, bad gap, or no pair at all.
    """

    def __init__(self, root, seqs: Sequence, gaps: Sequence[int] = (PAPER_GAP,),
                 augmentation: Optional[Augmentation] = PAPER_AUGMENTATION,
                 sensor: Union[SensorConfig, Mapping[str, SensorConfig], None] = None,
                 seed: int = 0,
                 max_pairs: Optional[int] = None, labels: Optional[Dict[str, object]] = None,
                 heading: Union[str, float, Mapping[str, float]] = "off"):
        self.root = Path(root)
        if not self.root.is_dir():
            raise DatasetError(f"dataset root not found: {self.root}")
        seqs = [sequence_key(s) for s in seqs]
        if not seqs:
            raise DatasetError("no sequences given")
        gaps = [int(g) for g in gaps]
        if not gaps or min(gaps) < 1:
            raise DatasetError(f"gaps must be >= 1, got {gaps}")
        self.gaps = gaps
        self.augmentation = augmentation
        if isinstance(sensor, Mapping):
            sensor = {sequence_key(k): v for k, v in sensor.items()}
            missing = [q for q in seqs if q not in sensor]
            if missing:
                raise DatasetError(f"no sensor geometry for sequence(s) {missing}")
            if len({(v.height, v.width) for v in sensor.values()}) > 1:
                raise DatasetError("per-sequence sensors must share one image size, got "
                                   + ", ".join(f"{k}: {v.height} x {v.width}"
                                               for k, v in sensor.items()))
        self.sensor = sensor
        self.seed = int(seed)
        self.epoch = 0
        self.sequences: Dict[str, KittiSequence] = {}
        self.pseudo: Dict[str, object] = {}       # sequences trained on pseudo labels
        self.pairs: List[Pair] = []
        #: degrees each sequence is turned by (0: as it is); see the module docstring
        self.headings: Dict[str, float] = {}
        labels = {sequence_key(k): v for k, v in (labels or {}).items()}
        for seq in dict.fromkeys(seqs):
            try:
                s = KittiSequence(self.root, seq)
            except KittiFormatError as exc:
                raise DatasetError(f"sequence {seq} under {self.root}: {exc}") from None
            lab = None
            if not s.has_ground_truth:
                lab = labels.get(s.seq)
                if lab is None:
                    raise DatasetError(
                        f"sequence {seq} under {self.root} has no ground-truth poses "
                        f"({self.root / 'poses' / (s.seq + '.txt')}); --pseudo-labels trains "
                        "on the pipeline's verified poses instead")
                if len(lab) != len(s):
                    raise DatasetError(f"pseudo labels of sequence {seq} cover {len(lab)} "
                                       f"scans, the sequence has {len(s)}")
                self.pseudo[s.seq] = lab
            self.sequences[s.seq] = s
            self.headings[s.seq] = self._heading_of(s, lab, heading)
            for g in gaps:
                if g < len(s):
                    self.pairs.extend((s.seq, i, j) for i, j in s.pairs(g)
                                      if lab is None or lab.pair_ok(i, j))
        if not self.pairs:
            lens = {k: len(v) for k, v in self.sequences.items()}
            raise DatasetError(f"no pairs at gaps {gaps} in sequences {lens} (scans per sequence)")
        if max_pairs is not None and 0 < max_pairs < len(self.pairs):
            keep = np.unique(np.round(np.linspace(0, len(self.pairs) - 1, max_pairs)).astype(int))
            self.pairs = [self.pairs[k] for k in keep]

    @staticmethod
    def _heading_of(s: KittiSequence, lab, heading) -> float:
        from ..odometry.heading import heading_from_poses, parse_heading

        if isinstance(heading, Mapping):
            return float({sequence_key(k): v for k, v in heading.items()}.get(s.seq, 0.0))
        mode = parse_heading(heading)
        if mode == "off":
            return 0.0
        if mode != "auto":
            return float(mode)
        poses = lab.poses_lidar if lab is not None else s.poses_lidar
        poses = poses[np.isfinite(poses).all(axis=(1, 2))]
        return float(heading_from_poses(poses).heading_deg or 0.0)

    def _turn(self, seq: str) -> Optional[np.ndarray]:
        """(4, 4) Rz(-heading) of a sequence, or None when it is not turned."""
        h = self.headings.get(seq, 0.0)
        return None if h == 0.0 else yaw_transform(-h)

    # -------------------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.pairs)

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draw of this epoch (call before creating the iterator)."""
        self.epoch = int(epoch)

    def describe(self) -> Dict[str, object]:
        """Plain-data summary (for checkpoints and model cards)."""
        return {"root": str(self.root), "seqs": list(self.sequences), "gaps": list(self.gaps),
                "pairs": len(self.pairs), "pseudo_labelled": sorted(self.pseudo),
                "headings_deg": {k: v for k, v in self.headings.items() if v != 0.0},
                "scans": {k: len(v) for k, v in self.sequences.items()},
                "augmentation": (None if self.augmentation is None
                                 else dataclasses.asdict(self.augmentation))}

    def rotation(self, index: int, epoch: Optional[int] = None) -> np.ndarray:
        """(3, 3) augmentation rotation of item ``index`` in ``epoch`` (identity without)."""
        if self.augmentation is None:
            return np.eye(3)
        ep = self.epoch if epoch is None else int(epoch)
        rng = np.random.default_rng([self.seed, ep, int(index)])
        return augmentation_rotation(rng, self.augmentation)

    def sample(self, index: int, epoch: Optional[int] = None) -> Dict[str, np.ndarray]:
        """Raw arrays of one item.

        Returns:
            dict with ``source`` (N, 3) float32 (augmented), ``target`` (M, 3) float32,
            both turned by the sequence's heading, ``T`` (4, 4) float64 ground truth of the
            augmented pair, ``T_raw`` (4, 4) of the un-augmented (turned) pair, ``R_aug``
            (3, 3), ``pair`` (seq, i, j).
        """
        if not 0 <= index < len(self.pairs):
            raise IndexError(f"pair index {index} out of range [0, {len(self.pairs)})")
        seq, i, j = self.pairs[index]
        s = self.sequences[seq]
        target = np.ascontiguousarray(s.scan(i)[:, :3], dtype=np.float32)
        source = s.scan(j)[:, :3].astype(np.float64)
        T_raw = self.pseudo[seq].pair_gt(i, j) if seq in self.pseudo else s.pair_gt(i, j)
        M = self._turn(seq)
        if M is not None:        # the sequence seen driving along +x (module docstring)
            target = np.ascontiguousarray(target @ M[:3, :3].T, dtype=np.float32)
            source = source @ M[:3, :3].T
            T_raw = M @ T_raw @ M.T
        R = self.rotation(index, epoch)
        source = (source @ R.T).astype(np.float32)
        T = T_raw @ invert_transform(make_transform(R))
        return {"source": source, "target": target, "T": T, "T_raw": T_raw, "R_aug": R,
                "pair": (seq, i, j)}

    def __getitem__(self, key) -> Dict[str, object]:
        """One item as tensors.

        Args:
            key: an index (augmentation of the current ``epoch``) or an (epoch, index) pair,
                which is how ``EpochSampler``-style samplers keep persistent workers in step.
        Returns:
            dict with ``q`` (4,) float32 ground-truth quaternion (w, x, y, z), ``t`` (3,)
            float32, ``T`` (4, 4) float64, ``index`` int, ``pair`` (seq, i, j), and either
            ``source`` (N, 3) / ``target`` (M, 3) float32 points (no sensor) or
            ``img_s``, ``img_t`` (H, W, 3) float32 images and ``m_s``, ``m_t`` (H, W) masks.
        """
        if isinstance(key, (tuple, list)):
            epoch, index = int(key[0]), int(key[1])
        else:
            epoch, index = None, int(key)
        a = self.sample(index, epoch)
        T = a["T"]
        item: Dict[str, object] = {
            "q": torch.from_numpy(matrix_to_quat_np(T[:3, :3]).astype(np.float32)),
            "t": torch.from_numpy(T[:3, 3].astype(np.float32)),
            "T": torch.from_numpy(T),
            "index": int(index),
            "pair": a["pair"],
        }
        src = torch.from_numpy(a["source"])
        tgt = torch.from_numpy(a["target"])
        if self.sensor is None:
            item["source"], item["target"] = src, tgt
        else:
            from ..model.projection import project

            sensor = (self.sensor[a["pair"][0]] if isinstance(self.sensor, dict)
                      else self.sensor)
            img_s, m_s = project(src[None], sensor)
            img_t, m_t = project(tgt[None], sensor)
            item.update(img_s=img_s[0], m_s=m_s[0], img_t=img_t[0], m_t=m_t[0])
        return item


def collate_pairs(items: Sequence[Dict[str, object]]) -> Dict[str, object]:
    """Batch items of ``PairDataset``.

    Returns:
        dict with ``q`` (B, 4), ``t`` (B, 3), ``T`` (B, 4, 4) float64, ``index`` (B,) long,
        ``pairs`` list of (seq, i, j), and either ``source`` (B, N_max, 3),
        ``source_valid`` (B, N_max) bool, ``target`` (B, M_max, 3), ``target_valid``
        (points, padded with ``projection.pad_batch``) or ``img_s``, ``img_t`` (B, H, W, 3),
        ``m_s``, ``m_t`` (B, H, W) (images).
    """
    from ..model.projection import pad_batch

    if not items:
        raise ValueError("collate_pairs: empty batch")
    out: Dict[str, object] = {
        "q": torch.stack([it["q"] for it in items]),
        "t": torch.stack([it["t"] for it in items]),
        "T": torch.stack([it["T"] for it in items]),
        "index": torch.tensor([it["index"] for it in items], dtype=torch.long),
        "pairs": [it["pair"] for it in items],
    }
    if "img_s" in items[0]:
        for k in ("img_s", "m_s", "img_t", "m_t"):
            out[k] = torch.stack([it[k] for it in items])
    else:
        out["source"], out["source_valid"] = pad_batch([it["source"] for it in items])
        out["target"], out["target_valid"] = pad_batch([it["target"] for it in items])
    return out


#: Seconds a DataLoader worker lives on after SIGTERM (see ``worker_init``).
WORKER_TERM_GRACE_S = 60.0


def _deferred_exit(signum, frame) -> None:
    import threading

    t = threading.Timer(WORKER_TERM_GRACE_S, os._exit, args=(0,))
    t.daemon = True
    t.start()


def worker_init(worker_id: int) -> None:
    """DataLoader worker init: one torch thread (projection is its only torch op), SIGINT
    ignored and SIGTERM deferred by ``WORKER_TERM_GRACE_S``.

    Ctrl-C or ``kill -- -PGID`` reach the workers too; were they to die at once, the
    DataLoader would raise in the middle of the training step. This way the training process
    finishes its step, saves a checkpoint and stops its workers itself; a worker whose
    trainer never does exits on its own after the grace time.
    """
    import signal

    torch.set_num_threads(1)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, _deferred_exit)
