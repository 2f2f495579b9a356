"""Any recording as a KITTI-layout sequence: a KITTI root, a rosbag2 bag (any PointCloud2
layout the decoder reads) or a folder of PCD scans. ``run``, ``eval`` and ``train`` take all
three where they take a KITTI root; a bag or PCD folder is converted once (``bag2kitti`` /
``pcd2kitti``, the same code) into a cache folder keyed by its path, size and modification
time, and reused while it is unchanged.

    root, seq = as_kitti("/data/drive.mcap_folder")     # -> (cache root, "00")
"""
from __future__ import annotations

import argparse
import hashlib
import os
from pathlib import Path
from typing import Optional, Tuple

def cache_dir() -> Path:
    """Where converted recordings go: ``inputs/`` in the project's one cache folder
    (``registration.compiled.default_cache_dir``: $REGFORMER_CACHE, else the XDG cache)."""
    from ..registration.compiled import default_cache_dir

    return default_cache_dir() / "inputs"


def kind_of(path: str | os.PathLike) -> str:
    """'kitti' (has sequences/), 'bag' (a rosbag2 folder or file), 'pcd' (a folder with
    .pcd files) or '' (none of them)."""
    p = Path(path)
    if (p / "sequences").is_dir():
        return "kitti"
    if (p / "metadata.yaml").is_file() or p.suffix in (".mcap", ".db3") or (
            p.is_dir() and any(p.glob("*.mcap")) or p.is_dir() and any(p.glob("*.db3"))):
        return "bag"
    if p.is_dir() and any(p.glob("*.pcd")):
        return "pcd"
    return ""


def _stamp(path: Path) -> str:
    """Identity of a recording's content: path, file sizes and modification times."""
    h = hashlib.sha1(str(path.resolve()).encode())
    files = [path] if path.is_file() else sorted(f for f in path.rglob("*") if f.is_file())
    for f in files:
        st = f.stat()
        h.update(f"{f.name}:{st.st_size}:{st.st_mtime_ns}".encode())
    return h.hexdigest()[:16]


def as_kitti(path: str | os.PathLike, seq: Optional[str] = None, topic: str = "/points",
             gt_topic: str = "/ground_truth", poses: Optional[str] = None,
             progress: bool = True) -> Tuple[str, Optional[str]]:
    """A recording -> (KITTI root, sequence id). A KITTI root comes back as it is (with
    ``seq``); a bag or a PCD folder is converted into the cache (sequence "00") unless done.

    Raises:
        ValueError: the path is none of the three, or the conversion fails (the reason).
    """
    from ..cli.main import CliError

    p = Path(path)
    kind = kind_of(p)
    if kind == "kitti":
        return str(p), seq
    if not kind:
        raise ValueError(f"{p} is not a KITTI-layout root (no sequences/), a rosbag2 bag or a "
                         "folder of .pcd scans")
    key = _stamp(p) + hashlib.sha1(f"{topic}|{gt_topic}|{poses}".encode()).hexdigest()[:8]
    out = cache_dir() / f"{kind}_{key}"
    done = out / "sequences" / "00" / ".complete"
    if done.is_file():
        return str(out), "00"
    if kind == "bag":
        from ..cli import bag2kitti as conv
        args = argparse.Namespace(bag=str(p), out_root=str(out), seq="00", topic=topic,
                                  gt_topic=gt_topic, no_poses=False, min_points=100,
                                  overwrite=True, no_progress=not progress)
    else:
        from ..cli import pcd2kitti as conv
        args = argparse.Namespace(pcd_dir=str(p), out_root=str(out), seq="00", list=None,
                                  poses=poses, rate=10.0, times=None, min_points=100,
                                  overwrite=True, no_progress=not progress)
    try:
        conv.run(args)
    except CliError as exc:
        raise ValueError(f"converting {p}: {exc}") from None
    done.write_text(str(p.resolve()) + "\n")
    return str(out), "00"
