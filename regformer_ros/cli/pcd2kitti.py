"""``regformer pcd2kitti DIR OUT_ROOT``: a folder of PCD scans as a KITTI-layout sequence, the
way in for ``run``, ``eval`` and ``train`` (users keep their scans as PCD files).

Writes OUT_ROOT/sequences/XX/{velodyne/NNNNNN.bin (x, y, z, intensity 0-1 float32),
times.txt, calib.txt (Tr = identity: the sequence's frame is the LiDAR's)} and, with
``--poses``, OUT_ROOT/poses/XX.txt (KITTI rows in the LiDAR frame, one per scan in order).

Scan order: ``--list FILE`` (one path per line, relative to DIR, or to the list's own folder
when DIR is omitted with ``-``), else DIR's ``*.pcd`` in natural order (``2.pcd`` before
``10.pcd``). Times are ``--rate`` Hz apart unless ``--times FILE`` gives one per scan.

Files that cannot be read, or hold fewer than ``--min-points`` finite points, stop the
conversion with the file's name (a skipped file would shift every later pose): fix or drop
them from the list.

    regformer pcd2kitti ~/scans /data/my_drive --seq 00 --rate 10
    regformer pcd2kitti .cache/raw/kitti_raw_154 .cache/real/kitti_raw --list files.txt \\
        --poses kitti_raw_154_reference_poses.txt
"""
from __future__ import annotations

import argparse
import re
from pathlib import Path
from typing import List, Optional

from .main import CliError, prepare_sequence_dir


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("pcd_dir", metavar="DIR", help="folder holding the .pcd files")
    p.add_argument("out_root", metavar="OUT_ROOT", help="KITTI-layout root to write into")
    p.add_argument("--seq", default="00", help="sequence id to write (default: 00)")
    p.add_argument("--list", metavar="FILE",
                   help="the scans in order, one path per line (relative to DIR); lines "
                        "starting with # are ignored. Default: DIR/*.pcd in natural order")
    p.add_argument("--poses", metavar="FILE",
                   help="reference poses, KITTI rows (3 x 4) in the LiDAR frame, one per scan "
                        "in order: written as poses/XX.txt (identity Tr)")
    p.add_argument("--rate", type=float, default=10.0,
                   help="scan rate (Hz) for times.txt when --times is not given "
                        "(default: %(default)s)")
    p.add_argument("--times", metavar="FILE",
                   help="one timestamp (s) per scan, in order: copied as times.txt")
    p.add_argument("--min-points", type=int, default=100,
                   help="a scan with fewer finite points stops the conversion "
                        "(default: %(default)s)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the scans of an existing sequence")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def natural_key(path: Path):
    """Sort key that orders ``2.pcd`` before ``10.pcd``."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", path.name)]


def scan_files(pcd_dir: Path, listing: str | None) -> List[Path]:
    """The PCD files in order (CliError when there are none or a listed one is missing)."""
    if listing:
        lp = Path(listing)
        if not lp.is_file():
            raise CliError(f"--list {listing}: no such file")
        names = [ln.strip() for ln in lp.read_text().splitlines()
                 if ln.strip() and not ln.lstrip().startswith("#")]
        files = []
        for name in names:
            cand = [pcd_dir / name, pcd_dir / Path(name).name]
            hit = next((c for c in cand if c.is_file()), None)
            if hit is None:
                raise CliError(f"--list: {name} not found under {pcd_dir}")
            files.append(hit)
    else:
        if not pcd_dir.is_dir():
            raise CliError(f"{pcd_dir}: not a folder")
        files = sorted(pcd_dir.glob("*.pcd"), key=natural_key)
    if not files:
        raise CliError(f"no .pcd files in {pcd_dir}")
    return files


def run(args: argparse.Namespace) -> int:
    import numpy as np

    from ..data.kitti import write_calib, write_poses
    from ..data.simulate import normalize_seq
    from ..fileio import atomic_write

    try:
        seq = normalize_seq(args.seq)
    except ValueError as exc:
        raise CliError(str(exc)) from None
    if not (args.rate > 0 and np.isfinite(args.rate)):
        raise CliError(f"--rate must be a positive number of Hz, got {args.rate}")
    files = scan_files(Path(args.pcd_dir), args.list)
    poses = _poses(args, len(files))
    times = _times(args, len(files))
    seq_dir, vel, pose_file = prepare_sequence_dir(args.out_root, seq, args.overwrite)
    counts = _write_scans(args, files, vel)
    write_calib(seq_dir / "calib.txt", np.eye(4))
    with atomic_write(seq_dir / "times.txt") as tmp:
        tmp.write_text("".join(f"{t:.6f}\n" for t in times))
    if poses is not None:
        write_poses(pose_file, poses)
    print(f"wrote {len(files)} scans ({min(counts)}-{max(counts)} points) to {seq_dir}"
          + (f" and {len(files)} poses to {pose_file}" if poses is not None else ""))
    return 0


def _poses(args: argparse.Namespace, n: int) -> Optional["np.ndarray"]:
    """--poses (KITTI lines, one per scan) -> (n, 4, 4), or None without it."""
    from ..data.kitti import KittiFormatError, read_poses

    if not args.poses:
        return None
    try:
        poses = read_poses(args.poses)
    except (OSError, KittiFormatError) as exc:
        raise CliError(f"--poses: {exc}") from None
    if len(poses) != n:
        raise CliError(f"--poses {args.poses}: {len(poses)} poses for {n} scans")
    return poses


def _times(args: argparse.Namespace, n: int) -> "np.ndarray":
    """(n,) seconds from the first scan: --times (increasing stamps), else 1 / --rate apart."""
    import numpy as np

    if not args.times:
        return np.arange(n, dtype=np.float64) / args.rate
    try:
        times = np.loadtxt(args.times, dtype=np.float64, ndmin=1)
    except (OSError, ValueError) as exc:
        raise CliError(f"--times: {exc}") from None
    if len(times) != n or not np.all(np.diff(times) > 0):
        raise CliError(f"--times {args.times}: needs {n} increasing stamps, got {len(times)}")
    return times - times[0]


def _write_scans(args: argparse.Namespace, files: List[Path], vel: Path) -> List[int]:
    """Each PCD file as velodyne/NNNNNN.bin (finite points, intensity in [0, 1]) -> the
    points written per scan. A file that does not parse, or has fewer than --min-points
    finite points, stops the conversion with its name."""
    import numpy as np
    from tqdm import tqdm

    from ..data.kitti import write_scan
    from ..data.pcd import PcdError, intensity_0_1, read_pcd
    from ..fileio import atomic_write

    counts = []
    for i, f in enumerate(tqdm(files, desc="pcd2kitti", unit="scan", disable=args.no_progress)):
        try:
            cloud = read_pcd(f)
        except PcdError as exc:
            raise CliError(str(exc)) from None
        ok = np.isfinite(cloud.xyz).all(axis=1)
        if int(ok.sum()) < args.min_points:
            raise CliError(f"{f}: {int(ok.sum())} finite points, fewer than "
                           f"--min-points={args.min_points}")
        pts = np.concatenate([cloud.xyz[ok], intensity_0_1(cloud)[ok, None]], axis=1)
        with atomic_write(vel / f"{i:06d}.bin") as tmp:
            write_scan(tmp, pts)
        counts.append(int(ok.sum()))
    return counts
