"""numpy's BLAS on one thread.

numpy's bundled OpenBLAS starts one thread per core for any matrix product past a small size
(an (N, 3) @ (3, 3) of 1,000 points already), and those threads keep spinning after it. On 2
cores they took the CPU from the torch encoder that ran next: 34 -> 49-84 ms for one HDL-32E
scan after a product of 1,000 / 64,000 points (``docs/speed/probes/blas_threads.py``;
``docs/speed/README.md``, "BLAS threads"). Every product here is small
(points times a 3 x 3 rotation, 4 x 4 poses); torch and small_gicp bring their own threads.

``OPENBLAS_NUM_THREADS`` is set to 1 unless the user set it (a BLAS loaded after this reads
it), and the OpenBLAS that numpy already loaded is told the same through its own
``*_set_num_threads``. Nothing else changes; a user's value wins.
"""
from __future__ import annotations

import ctypes
import glob
import os

#: the setters numpy's OpenBLAS builds export (scipy-openblas 64-bit first)
_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
            "openblas_set_num_threads64_", "openblas_set_num_threads")


def limit_blas_threads() -> int:
    """Apply ``OPENBLAS_NUM_THREADS`` (default 1) -> the thread count set, or 0 when no
    OpenBLAS of numpy's was found (then only the variable is set)."""
    n = int(os.environ.setdefault("OPENBLAS_NUM_THREADS", "1") or 1)
    try:
        import numpy
    except ImportError:
        return 0
    root = os.path.dirname(numpy.__file__)
    for path in sorted(glob.glob(os.path.join(root, "..", "numpy.libs", "*openblas*"))
                       + glob.glob(os.path.join(root, ".libs", "*openblas*"))):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _SETTERS:
            setter = getattr(lib, name, None)
            if setter is not None:
                setter(ctypes.c_int(n))
                return n
    return 0
