#!/usr/bin/env python3
"""Does the compiled pair graph hold the GIL? A Python thread ticking every 1 ms while the
plain AOTInductor runner and the no-GIL runner (registration/nogil.py) each run the pair
graph 4 times on a real scan pair -> ms per call and the longest stall of the ticker.

    .venv/bin/python benchmarks/gil_check.py      # after `regformer compile`
"""
import threading, time, numpy as np, torch
from regformer_ros.registration.registrar import Registrar, flush_denormals
from regformer_ros.registration import compiled as C
from regformer_ros.data.kitti import KittiSequence
from regformer_ros.registration.nogil import load_extension
from regformer_ros.registration.compiled import default_cache_dir
mod = load_extension(default_cache_dir())
assert mod is not None, "the no-GIL runner is not built: regformer compile"
ks = KittiSequence(str(__import__("pathlib").Path(__file__).resolve().parents[1] / ".cache/real/kitti_raw"),"00"); a, b = ks.scan(10), ks.scan(11)
res = {}
def A():
    flush_denormals(); torch.set_num_threads(2)
    reg = Registrar.load(backend="aoti"); ea, eb = reg.encode([a, b])
    comp = reg.compiled
    flat = [t for st in eb for t in st] + [t for st in ea for t in st]
    ng = mod.NoGilLoader(str(comp.directory / C.PAIR_FILE))
    from torch._inductor import aoti_load_package
    plain = aoti_load_package(str(comp.directory / C.PAIR_FILE))   # the runner that holds the GIL
    o1 = plain.loader.run(flat)[0]; o2 = ng.run(flat)[0]
    print("equal:", torch.equal(o1, o2))
    res["ready"] = True
    while not res.get("go"): time.sleep(0.01)
    for name, fn in (("gil", lambda: plain.loader.run(flat)), ("nogil", lambda: ng.run(flat))):
        res["mode"] = name; time.sleep(0.05)
        t0 = time.perf_counter()
        for _ in range(4): fn()
        res[name] = (time.perf_counter() - t0) / 4
    res["done"] = True
th = threading.Thread(target=A); th.start()
while not res.get("ready"): time.sleep(0.05)
res["go"] = True
stalls = {}; last = time.perf_counter()
while not res.get("done"):
    time.sleep(0.001); now = time.perf_counter(); stalls.setdefault(res.get("mode"), []).append(now - last); last = now
th.join()
for k in ("gil", "nogil"):
    s = np.array(stalls.get(k, [0])); print(k, f"{res[k]*1e3:.0f} ms per call; python thread max stall {s.max()*1e3:.1f} ms")
