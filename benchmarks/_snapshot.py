"""Record a snapshot (name -> array) to an .npz, or compare one with a recorded file bit for
bit: the shared end of ``behaviour_snapshot.py`` and ``train_snapshot.py``."""
from __future__ import annotations

from pathlib import Path
from typing import Dict

import numpy as np


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    """Bit for bit: dtype, shape and bytes (so NaN equals NaN and -0.0 is not 0.0)."""
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def record_or_compare(mode: str, file, snap: Dict[str, np.ndarray]) -> int:
    """``mode`` "record": write ``snap`` to ``file``; "compare": print how it differs from the
    recorded one (the largest difference is over float arrays). -> exit status (1 when anything
    differs, is missing or is new)."""
    file = Path(file)
    if mode == "record":
        file.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(file, **snap)
        print(f"recorded {len(snap)} arrays to {file}")
        return 0
    with np.load(file) as npz:
        ref = {k: npz[k] for k in npz.files}
    common = sorted(set(ref) & set(snap))
    missing, new = sorted(set(ref) - set(snap)), sorted(set(snap) - set(ref))
    differ = [k for k in common if not _same(ref[k], np.asarray(snap[k]))]
    worst = max((float(np.nanmax(np.abs(ref[k].astype(np.float64) - snap[k])))
                 for k in differ if ref[k].shape == np.shape(snap[k]) and ref[k].size
                 and ref[k].dtype.kind == "f"), default=0.0)
    print(f"{len(common)} arrays compared: {len(differ)} differ (largest difference "
          f"{worst:.3g}), {len(missing)} missing, {len(new)} new")
    for kind, keys in (("differs", differ), ("missing", missing), ("new", new)):
        for k in keys[:20]:
            print(f"  {kind}: {k}")
    return 1 if differ or missing or new else 0
