#!/usr/bin/env python3
"""The torch encoder of one real HDL-32E scan, alone and right after a numpy (N, 3) @ (3, 3)
product: with numpy's OpenBLAS on one thread (``regformer_ros.blas``, the default) and on its
own default (``OPENBLAS_NUM_THREADS=2`` here, one per core).

    .venv/bin/python benchmarks/blas_threads.py; OPENBLAS_NUM_THREADS=2 .venv/bin/python benchmarks/blas_threads.py

Prints the median encode ms of 12 rounds each ("none": no product before it).
"""
import sys, time, numpy as np, torch
sys.path.insert(0, __file__.rsplit('/benchmarks/', 1)[0])
from regformer_ros.data.kitti import KittiSequence
from regformer_ros.registration.registrar import Registrar
from regformer_ros.sensors import detect_sensor
seq=KittiSequence(__file__.rsplit('/benchmarks/', 1)[0] + '/.cache/real/hdl32e','00'); c=seq.scan(3)[:,:3].copy()
reg=Registrar.load('default', sensor=detect_sensor(c).geometry, backend='eager'); reg.adapt_to(reg.lidar)
c=reg.clean(c); R32=np.eye(3,dtype=np.float32)
res={k:[] for k in ['none','f32']}
for r in range(12):
    for k in res:
        if k=='f32': c @ R32.T
        t0=time.perf_counter(); reg.encode([c]); res[k].append((time.perf_counter()-t0)*1e3)
print({k: round(float(np.median(v)),1) for k,v in res.items()})
