#!/usr/bin/env python3
"""Run ``regformer_ros.ros.node`` with a sampling profiler thread (a diagnostic for the soak).

    python benchmarks/_stack_sampler.py OUT.json PERIOD_S -- --ros-args ...

Every 10 ms a daemon thread records, for each other thread, its innermost frames in this
repository or in rclpy (file:line function); every PERIOD_S seconds the counts go into a new
window. OUT.json gets [{"t_s": end of window, "threads": {thread name: {frame: count}}}].
"""
import json
import os
import runpy
import sys
import threading
import time
import traceback


def _where(frame) -> str:
    stack = traceback.extract_stack(frame)
    keep = [f for f in stack if "regformer_ros" in f.filename or "rclpy" in f.filename]
    f = (keep or stack)[-1]
    inner = stack[-1]
    return (f"{os.path.basename(f.filename)}:{f.lineno} {f.name}"
            + ("" if inner is f else f" > {os.path.basename(inner.filename)}:{inner.lineno} "
                                     f"{inner.name}"))


def main() -> None:
    out, period = sys.argv[1], float(sys.argv[2])
    sys.argv = [sys.argv[0]] + sys.argv[4:]          # drop OUT PERIOD --
    windows, counts, t0 = [], {}, time.monotonic()

    def sample():
        nonlocal counts
        me = threading.get_ident()
        next_cut = t0 + period
        while True:
            time.sleep(0.01)
            names = {t.ident: t.name for t in threading.enumerate()}
            for ident, frame in sys._current_frames().items():
                if ident == me:
                    continue
                d = counts.setdefault(names.get(ident, str(ident)), {})
                w = _where(frame)
                d[w] = d.get(w, 0) + 1
            if time.monotonic() >= next_cut:
                windows.append({"t_s": next_cut - t0, "threads": counts})
                counts = {}
                next_cut += period
                with open(out, "w") as f:
                    json.dump(windows, f)

    threading.Thread(target=sample, daemon=True, name="sampler").start()
    runpy.run_module("regformer_ros.ros.node", run_name="__main__")


if __name__ == "__main__":
    main()
