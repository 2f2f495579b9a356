#!/usr/bin/env python3
"""Is this machine's CPU steady under sustained load? (For reading soak curves.)

    .venv/bin/python docs/reliability/probes/cpu_steadiness.py --duration 420 --workers 2

Runs ``--workers`` processes that multiply 256 x 256 float64 matrices in a loop (one thread
each) and prints, every 10 s, the total matrix products per second and each worker's CPU
time per wall second. On a steady machine both stay flat; a drop with CPU time still ~100 %
means the cores got slower (host throttling), a drop of CPU time means the workers were
descheduled.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time


def _worker(q, stop_at):
    os.environ["OMP_NUM_THREADS"] = "1"
    import numpy as np
    a = np.random.default_rng(0).random((256, 256))
    n, t_last, c_last = 0, time.monotonic(), time.process_time()
    while time.monotonic() < stop_at:
        a = a @ a
        a /= np.abs(a).max()
        n += 1
        now = time.monotonic()
        if now - t_last >= 10.0:
            c = time.process_time()
            q.put((now, n / (now - t_last), (c - c_last) / (now - t_last)))
            n, t_last, c_last = 0, now, c


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=420.0)
    ap.add_argument("--workers", type=int, default=2)
    args = ap.parse_args()
    os.environ["OMP_NUM_THREADS"] = "1"
    q = mp.Queue()
    t0 = time.monotonic()
    procs = [mp.Process(target=_worker, args=(q, t0 + args.duration)) for _ in range(args.workers)]
    for p in procs:
        p.start()
    rows = {}
    while any(p.is_alive() for p in procs) or not q.empty():
        try:
            t, rate, cpu = q.get(timeout=1.0)
        except Exception:  # noqa: BLE001 - queue.Empty
            continue
        k = int((t - t0) // 10)
        rows.setdefault(k, []).append((rate, cpu))
        if len(rows[k]) == args.workers:
            print(f"{(k + 1) * 10:5d} s  {sum(r for r, _ in rows[k]):8.1f} products/s  "
                  f"CPU per worker {', '.join(f'{c:.2f}' for _, c in rows[k])}", flush=True)
    for p in procs:
        p.join()
    return 0


if __name__ == "__main__":
    sys.exit(main())
