#!/usr/bin/env python3
"""Does the compiled pair graph hold Python's GIL?

A Python thread ticks every 1 ms while the plain AOTInductor runner and the no-GIL runner
(``registration/nogil.py``) each run the pair graph ``--runs`` times on a real scan pair.
Prints whether both give the same output, the ms per call, and the longest stall of the
ticker during each (a runner that holds the GIL stalls it for the whole call).

    .venv/bin/python docs/speed/node_rate/probes/gil_check.py      # after `regformer compile`; needs
                                                  # .cache/real/kitti_raw (scripts/real_drives.sh)
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from pathlib import Path


REPO = next(p for p in Path(__file__).resolve().parents if (p / "package.xml").is_file())
sys.path.insert(0, str(REPO))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--kitti", default=str(REPO / ".cache/real/kitti_raw"),
                   help="KITTI-layout root whose scans 10 and 11 are the pair (sequence 00)")
    p.add_argument("--runs", type=int, default=4, help="calls per runner (default 4)")
    args = p.parse_args(argv)

    import torch
    from torch._inductor import aoti_load_package

    from regformer_ros.data.kitti import KittiSequence
    from regformer_ros.registration import compiled as aot
    from regformer_ros.registration.nogil import load_extension
    from regformer_ros.registration.registrar import Registrar, flush_denormals

    ext = load_extension(aot.default_cache_dir())
    if ext is None:
        p.error("the no-GIL runner is not built: run `regformer compile` first")
    seq = KittiSequence(args.kitti, "00")
    a, b = seq.scan(10), seq.scan(11)
    state = {"mode": None, "ready": threading.Event(), "go": threading.Event(),
             "done": threading.Event(), "ms": {}}

    def worker() -> None:
        # the network is loaded and run in this thread, as in the node
        flush_denormals()
        torch.set_num_threads(2)
        reg = Registrar.load(backend="aoti")
        ea, eb = reg.encode([a, b])
        flat = [t for stage in eb for t in stage] + [t for stage in ea for t in stage]
        package = str(reg.compiled.directory / aot.PAIR_FILE)
        plain = aoti_load_package(package)           # the runner that holds the GIL
        released = ext.NoGilLoader(package)
        print("same output:", torch.equal(plain.loader.run(flat)[0], released.run(flat)[0]))
        state["ready"].set()
        state["go"].wait()
        for name, fn in (("holds the GIL", lambda: plain.loader.run(flat)),
                         ("releases the GIL", lambda: released.run(flat))):
            state["mode"] = name
            time.sleep(0.05)
            t0 = time.perf_counter()
            for _ in range(args.runs):
                fn()
            state["ms"][name] = (time.perf_counter() - t0) / args.runs * 1e3
        state["done"].set()

    th = threading.Thread(target=worker)
    th.start()
    state["ready"].wait()
    state["go"].set()
    stalls, last = {}, time.perf_counter()
    while not state["done"].is_set():
        time.sleep(0.001)
        now = time.perf_counter()
        stalls.setdefault(state["mode"], []).append(now - last)
        last = now
    th.join()
    for name, ms in state["ms"].items():
        print(f"{name:17s} {ms:6.0f} ms per call; Python ticker's longest stall "
              f"{max(stalls.get(name, [0.0])) * 1e3:.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
