#!/usr/bin/env python3
"""Network (thread A) and GICP (thread B) on real scans: one after the other in one thread
against both threads side by side (pipelined across scans) -> ms per scan.

    .venv/bin/python benchmarks/pipeline_threads.py TORCH_THREADS GICP_THREADS seq|par

Needs .cache/real/kitti_raw (scripts/real_drives.sh). README, "Speed".
"""
import os, sys, threading, time
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
import numpy as np
tt, gt, mode = int(sys.argv[1]), int(sys.argv[2]), sys.argv[3]
from regformer_ros.data.kitti import KittiSequence
from regformer_ros.registration.refine import GeometricRefiner, RefineConfig, LocalMap
ks = KittiSequence(str(__import__("pathlib").Path(__file__).resolve().parents[1] / ".cache/real/kitti_raw"), "00")
scans = [ks.scan(i)[:, :3].copy() for i in range(12)]
N = 10
cfg = RefineConfig(threads=gt)
ref = GeometricRefiner(cfg)
lm = LocalMap(cfg)
state = {}
def net_setup():
    import torch
    from regformer_ros.registration.registrar import Registrar, flush_denormals
    flush_denormals(); torch.set_num_threads(tt)
    reg = Registrar.load()
    reg.register(scans[0], scans[1])
    state["reg"] = reg
    state["enc"] = reg.encode([scans[0]])[0]
def net_step(i):
    reg = state["reg"]
    e = reg.encode([scans[i % 12]])[0]
    lv = reg.register_encoded(e, state["enc"]); state["enc"] = e
    return lv
geo_prev = [ref.preprocess(scans[0])]
def gicp_step(i):
    g = ref.preprocess(scans[i % 12])
    r = ref.refine(g, geo_prev[0], [("a", np.eye(4)), ("b", np.eye(4))])
    lm.insert(g, np.eye(4)); lm.align(g, np.eye(4))
    geo_prev[0] = g
if mode == "seq":
    def work():
        net_setup()
        for i in range(2): net_step(i); gicp_step(i)
        t0 = time.perf_counter()
        for i in range(N): net_step(i); gicp_step(i)
        state["ms"] = (time.perf_counter() - t0) / N * 1e3
    th = threading.Thread(target=work); th.start(); th.join()
else:
    ready = threading.Event(); go = threading.Event(); out = {}
    def A():
        net_setup(); net_step(0); ready.set(); go.wait()
        t0 = time.perf_counter()
        for i in range(N): net_step(i)
        out["A"] = time.perf_counter() - t0
    def B():
        gicp_step(0); ready.wait(); go.wait()
        t0 = time.perf_counter()
        for i in range(N): gicp_step(i)
        out["B"] = time.perf_counter() - t0
    ta, tb = threading.Thread(target=A), threading.Thread(target=B)
    ta.start(); tb.start(); ready.wait(); time.sleep(0.5); go.set(); ta.join(); tb.join()
    state["ms"] = max(out.values()) / N * 1e3
    state["detail"] = {k: round(v / N * 1e3, 1) for k, v in out.items()}
print(f"torch {tt} gicp {gt} {mode}: {state['ms']:.1f} ms per scan {state.get('detail', '')}")
