"""KITTI odometry layout reader and writer.

Layout::

    ROOT/sequences/XX/velodyne/NNNNNN.bin   float32 (x, y, z, intensity) per point
    ROOT/sequences/XX/calib.txt             'Tr:' line = velodyne -> camera (3 x 4, row-major)
    ROOT/sequences/XX/times.txt             one timestamp (s) per scan
    ROOT/poses/XX.txt                       camera-frame poses, 3 x 4 row-major per line

Ground truth in the LiDAR frame: ``T_velo = Tr^-1 T_cam Tr``. A pair (i, j) follows the spec's
convention: target i, source j = i + gap, and its ground truth ``T_ts = P_i^-1 P_j`` maps source
points into the target frame.
"""
from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, List, Optional, Tuple

import numpy as np

from ..geometry import invert_transform, yaw_transform


class KittiFormatError(ValueError):
    """A KITTI file is missing or malformed."""


def _parse_3x4(values: List[float], where: str) -> np.ndarray:
    if len(values) != 12:
        raise KittiFormatError(f"{where}: expected 12 numbers, got {len(values)}")
    T = np.eye(4)
    T[:3, :4] = np.asarray(values, dtype=np.float64).reshape(3, 4)
    return T


def read_calib_tr(path: str | os.PathLike) -> np.ndarray:
    """Read the ``Tr`` (velodyne -> camera) line of a KITTI calib.txt as a 4 x 4 matrix.

    Accepts full KITTI files (P0..P3, Tr) and files that hold only the ``Tr`` line.
    """
    path = Path(path)
    if not path.is_file():
        raise KittiFormatError(f"calibration file not found: {path}")
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        key, _, rest = line.partition(":")
        if key.strip() == "Tr":
            try:
                vals = [float(v) for v in rest.split()]
            except ValueError:
                raise KittiFormatError(f"{path}:{lineno}: non-numeric value in Tr") from None
            return _parse_3x4(vals, f"{path}:{lineno}")
    raise KittiFormatError(f"{path}: no 'Tr:' line")


def read_poses(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI pose file (3 x 4 row-major per line) -> (N, 4, 4) float64."""
    path = Path(path)
    poses = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise KittiFormatError(f"{path}:{lineno}: non-numeric value") from None
        poses.append(_parse_3x4(vals, f"{path}:{lineno}"))
    if not poses:
        return np.zeros((0, 4, 4))
    return np.stack(poses)


def write_poses(path: str | os.PathLike, poses: np.ndarray) -> None:
    """Write (N, 4, 4) poses in KITTI format (3 x 4 row-major per line), readable by evo."""
    poses = np.asarray(poses, dtype=np.float64)
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        for T in poses:
            f.write(" ".join(f"{v:.9e}" for v in T[:3, :4].reshape(-1)) + "\n")


def write_calib(path: str | os.PathLike, Tr: np.ndarray) -> None:
    """Write a KITTI-style calib.txt: P0..P3 (a nominal KITTI camera) and the Tr line."""
    P = "7.188560e+02 0.000000e+00 6.071928e+02 0.000000e+00 0.000000e+00 7.188560e+02 " \
        "1.852157e+02 0.000000e+00 0.000000e+00 0.000000e+00 1.000000e+00 0.000000e+00"
    lines = [f"P{i}: {P}" for i in range(4)]
    lines.append("Tr: " + " ".join(f"{v:.12e}" for v in np.asarray(Tr)[:3, :4].reshape(-1)))
    Path(path).write_text("\n".join(lines) + "\n")


def read_scan(path: str | os.PathLike) -> np.ndarray:
    """Read a velodyne .bin file -> (N, 4) float32 (x, y, z, intensity)."""
    path = Path(path)
    try:
        raw = np.fromfile(path, dtype=np.float32)
    except FileNotFoundError:
        raise KittiFormatError(f"scan not found: {path}") from None
    if raw.size % 4:
        raise KittiFormatError(f"{path}: size {raw.size * 4} bytes is not a whole number of points")
    return raw.reshape(-1, 4)


def write_scan(path: str | os.PathLike, points: np.ndarray) -> None:
    """Write (N, 4) (x, y, z, intensity) points as a float32 velodyne .bin file."""
    pts = np.ascontiguousarray(points, dtype=np.float32)
    if pts.ndim != 2 or pts.shape[1] != 4:
        raise ValueError(f"expected (N, 4) points, got {pts.shape}")
    pts.tofile(path)


class KittiSequence:
    """One KITTI odometry sequence.

    Attributes:
        root, seq: dataset root and two-digit sequence id.
        Tr: (4, 4) velodyne -> camera calibration.
        times: (N,) float64 timestamps in seconds.
        poses_cam: (N, 4, 4) camera-frame ground truth, or None (sequences 11-21).
        poses_lidar: (N, 4, 4) ground truth in the LiDAR frame, or None.
    """

    def __init__(self, root: str | os.PathLike, seq: str):
        self.root = Path(root)
        self.seq = f"{int(seq):02d}" if str(seq).isdigit() else str(seq)
        self.dir = self.root / "sequences" / self.seq
        vel = self.dir / "velodyne"
        if not vel.is_dir():
            raise KittiFormatError(f"no velodyne folder for sequence {self.seq}: {vel}")
        self.scan_paths = sorted(vel.glob("*.bin"))
        if not self.scan_paths:
            raise KittiFormatError(f"no .bin scans in {vel}")
        self.Tr = read_calib_tr(self.dir / "calib.txt")
        n = len(self.scan_paths)
        times_path = self.dir / "times.txt"
        if times_path.is_file():
            self.times = np.loadtxt(times_path, dtype=np.float64, ndmin=1)
            if len(self.times) < n:
                raise KittiFormatError(f"{times_path}: {len(self.times)} stamps for {n} scans")
            self.times = self.times[:n]
        else:
            self.times = np.arange(n, dtype=np.float64) * 0.1
        pose_path = self.root / "poses" / f"{self.seq}.txt"
        self.poses_cam: Optional[np.ndarray] = None
        self.poses_lidar: Optional[np.ndarray] = None
        if pose_path.is_file():
            poses = read_poses(pose_path)
            if len(poses) < n:
                raise KittiFormatError(f"{pose_path}: {len(poses)} poses for {n} scans")
            self.poses_cam = poses[:n]
            self.poses_lidar = cam_to_lidar_poses(self.poses_cam, self.Tr)

    def __len__(self) -> int:
        return len(self.scan_paths)

    @property
    def has_ground_truth(self) -> bool:
        return self.poses_lidar is not None

    def scan(self, i: int) -> np.ndarray:
        """(N, 4) float32 points (x, y, z, intensity) of scan i."""
        return read_scan(self.scan_paths[i])

    def pairs(self, gap: int) -> List[Tuple[int, int]]:
        """All pairs (target i, source i + gap) of the sequence."""
        if gap < 1:
            raise ValueError(f"gap must be >= 1, got {gap}")
        return [(i, i + gap) for i in range(len(self) - gap)]

    def pair_gt(self, i: int, j: int) -> np.ndarray:
        """Ground truth T_ts (4 x 4) mapping source scan j's points into target scan i's frame."""
        if self.poses_lidar is None:
            raise KittiFormatError(f"sequence {self.seq} has no ground-truth poses")
        return invert_transform(self.poses_lidar[i]) @ self.poses_lidar[j]


def cam_to_lidar_poses(poses_cam: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """Camera-frame poses -> LiDAR-frame poses: Tr^-1 T_cam Tr. (N, 4, 4) -> (N, 4, 4)."""
    return invert_transform(Tr) @ poses_cam @ Tr


def lidar_to_cam_poses(poses_lidar: np.ndarray, Tr: np.ndarray) -> np.ndarray:
    """LiDAR-frame poses -> camera-frame poses: Tr T_velo Tr^-1 (inverse of the above)."""
    return Tr @ poses_lidar @ invert_transform(Tr)


def turn_sequence(src_root: str | os.PathLike, seq: str, degrees: float,
                  dst_root: str | os.PathLike, dst_seq: str = "00") -> Path:
    """Copy a sequence with every scan turned about the LiDAR's z axis by ``degrees``, as if
    the LiDAR had been mounted turned by ``-degrees``: points p' = Rz p, LiDAR poses
    P' = Rz P Rz^-1 (its calib Tr and times kept) -> the new sequence folder. For the heading
    checks (``odometry.heading``, ``docs/adaptation/probes/turned_mounts.py``)."""
    src = KittiSequence(src_root, seq)
    M = yaw_transform(degrees)
    out = Path(dst_root) / "sequences" / dst_seq
    (out / "velodyne").mkdir(parents=True, exist_ok=True)
    for i, path in enumerate(src.scan_paths):
        pts = src.scan(i)
        pts[:, :3] = pts[:, :3] @ M[:3, :3].T.astype(np.float32)
        write_scan(out / "velodyne" / path.name, pts)
    write_calib(out / "calib.txt", src.Tr)
    np.savetxt(out / "times.txt", src.times, fmt="%.6f")
    if src.poses_lidar is not None:
        (Path(dst_root) / "poses").mkdir(parents=True, exist_ok=True)
        write_poses(Path(dst_root) / "poses" / f"{dst_seq}.txt",
                    lidar_to_cam_poses(M @ src.poses_lidar @ M.T, src.Tr))
    return out


def read_reference_increments(path: str | os.PathLike) -> Dict[Tuple[int, int], np.ndarray]:
    """A reference-increments file (``# i j T_ij (3x4, row-major)`` lines) -> {(i, j): (4, 4)
    T mapping scan j into scan i's frame} (as in ``shared/data/kitti00_frames0-5``)."""
    out: Dict[Tuple[int, int], np.ndarray] = {}
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        v = line.split()
        if len(v) != 14:
            raise KittiFormatError(f"{path}:{n}: expected 'i j' and 12 numbers, got {len(v)} fields")
        out[(int(v[0]), int(v[1]))] = _parse_3x4([float(x) for x in v[2:]], f"{path}:{n}")
    return out


def list_sequences(root: str | os.PathLike) -> List[str]:
    """Sequence ids present under ROOT/sequences."""
    d = Path(root) / "sequences"
    return sorted(p.name for p in d.iterdir() if (p / "velodyne").is_dir()) if d.is_dir() else []
