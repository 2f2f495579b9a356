"""The network lane in its own process, beside the tracking lane (``network`` "realtime").

    lane = LaneProcess(LaneSpec(weights="default"), on_result=handle)   # starts the process
    lane.wait_ready()                      # loaded, warmed up: info about the network
    lane.offer(step.job)                   # latest wins: taken whenever the lane is free
    ...                                    # handle(job, estimate, lane_ms) from its thread
    lane.close()

Why a process: small_gicp holds Python's GIL for a whole alignment, so a network lane in a
thread of the node would stall the tracking lane for its pair GICP (``lanes`` module
docstring). The child loads the network (``Registrar``), builds its own
``RegistrationPipeline`` and runs ``lanes.NetworkLane.register`` on each job: the code path of
``network`` "every_pair", on its own copy of the two scans. Each scan crosses once
(1.4 MB for 120k points, with the tracking lane's downsampled fine cloud, so that the child
skips the crop and the voxel grid): the child keeps the last ``LaneSpec.cache_scans`` scans,
with their encodings and GICP preprocessing, and this side mirrors which ones, so a scan that
was a pair's source is not sent again as a later pair's target.

The child runs at a lower priority (``LaneSpec.nice``) with ``torch_threads`` torch threads:
when the CPU is short, the tracking lane keeps its rate and the network lane's share falls.
Nothing here imports rclpy; the node and ``regformer run --network realtime`` use it.
"""
from __future__ import annotations

import logging
import os
import pickle
import threading
import time
import traceback
from collections import OrderedDict, deque
from dataclasses import dataclass, field, replace
from typing import Any, Callable, Deque, Dict, List, Optional, Tuple

import numpy as np

from ..registration.refine import RefineConfig
from .odometry import Frame, PairJob

__all__ = ["LaneSpec", "LaneProcess", "LaneError"]

log = logging.getLogger(__name__)

#: A scan as the child knows it: (epoch, index, revision).
ScanKey = Tuple[int, int, int]


def _send(conn, msg: tuple) -> None:
    """One message, pickled once (protocol 5) and written from a memoryview: Connection.send
    slices the remaining bytes of a large message at every 64 KB write, copying them each
    time with the GIL held (some 100 MB of copies for a job of two scans)."""
    conn.send_bytes(pickle.dumps(msg, protocol=5))


def _recv(conn) -> tuple:
    return pickle.loads(conn.recv_bytes())


class LaneError(RuntimeError):
    """The network lane's process could not start, or stopped."""


@dataclass(frozen=True)
class LaneSpec:
    """What the lane's process builds (picklable).

    Attributes:
        weights, device, sensor, min_points, backend, compiled_dir: as ``Registrar.load``
            takes them (``weights`` "untrained": a seeded untrained network).
        mount: (3, 3) the LiDAR's mount rotation the scans arrive levelled by (None: none).
        refine: "gicp" or "none" (the pipeline's refinement).
        refine_config: the GICP settings (live changes: :meth:`LaneProcess.set_refine_config`).
        torch_threads: torch intra-op threads of the lane (>= 1).
        refine_threads: small_gicp threads of the lane's pair GICP (>= 1).
        nice: the process's niceness increment (0 = the node's priority).
        cpus: the CPUs the process may run on (empty: any).
        duty: the share of the time the lane may work (0 < duty <= 1): after a pair that took
            t, the next is sent no sooner than t (1 / duty - 1) later (1: at once).
        cache_scans: scans the child keeps (their encodings and GICP preprocessing).
    """

    weights: str = "default"
    device: str = "cpu"
    sensor: Any = None
    min_points: int = 100
    backend: str = "auto"
    compiled_dir: Optional[str] = None
    mount: Optional[np.ndarray] = None
    refine: str = "gicp"
    refine_config: RefineConfig = field(default_factory=RefineConfig)
    torch_threads: int = 1
    refine_threads: int = 1
    nice: int = 10
    cpus: Tuple[int, ...] = ()
    duty: float = 1.0
    cache_scans: int = 8


# ------------------------------------------------------------------------------ the child
def _child_main(conn, spec: LaneSpec) -> None:
    """The lane's process: build, then register jobs until "stop" or the pipe closes."""
    import signal
    signal.signal(signal.SIGINT, signal.SIG_IGN)   # the parent's Ctrl-C: it stops us itself
    try:
        if spec.nice:
            try:
                os.nice(int(spec.nice))
            except OSError:
                pass
        if spec.cpus:
            try:
                os.sched_setaffinity(0, set(spec.cpus))
            except (OSError, ValueError):
                pass
        os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
        from .. import blas  # noqa: F401  (numpy's BLAS on one thread, before numpy works)
        import torch
        torch.set_num_threads(max(1, int(spec.torch_threads)))
        from ..registration.pipeline import RegistrationPipeline, Scan
        from ..registration.registrar import Registrar
        from .lanes import NetworkLane, lite

        t0 = time.perf_counter()
        reg = Registrar.load(spec.weights, spec.device, spec.sensor, spec.min_points,
                             backend=spec.backend, compiled_dir=spec.compiled_dir)
        cfg = replace(spec.refine_config, threads=max(1, int(spec.refine_threads)))
        pipe = RegistrationPipeline(reg, refine=spec.refine, refine_config=cfg,
                                    odometry="pairs")
        notes = [reg.backend_note]
        if spec.sensor is not None:
            notes.append(reg.adapt_to(spec.sensor, spec.mount))
        pipe.set_mount(spec.mount)
        rng = np.random.default_rng(0)
        pts = rng.normal(size=(max(2000, 2 * spec.min_points), 3)).astype(np.float32) * 10.0
        try:
            reg.register(pts, pts)     # the first pass pays one-off initialisation costs
        except Exception as exc:  # noqa: BLE001 - a warm-up failure is reported, not fatal
            notes.append(f"warm-up registration failed: {exc}")
        lane = NetworkLane(pipe)
        s = reg.sensor
        _send(conn, ("ready", {
            "trained": bool(reg.trained), "weights": str(reg.weights_path or spec.weights),
            "device": str(reg.device), "backend": reg.backend, "notes": notes,
            "image": f"{s.height}x{s.width}", "describe": pipe.describe(tracking=False),
            "load_s": time.perf_counter() - t0, "pid": os.getpid(),
            "torch_threads": torch.get_num_threads()}))
    except BaseException as exc:  # noqa: BLE001 - handed to the parent
        _send(conn, ("error", f"{type(exc).__name__}: {exc}\n{traceback.format_exc()}"))
        return
    cache: "OrderedDict[ScanKey, Any]" = OrderedDict()
    while True:
        try:
            msg = _recv(conn)
        except (EOFError, OSError):
            return
        kind = msg[0]
        if kind == "stop":
            return
        try:
            if kind == "job":
                _, job_id, scans, prior, heading = msg
                if any(p is None and key not in cache for key, p in scans):
                    _send(conn, ("missing", job_id))   # the parent sends the points again
                    continue
                t_in = time.perf_counter()
                frames = []
                for key, payload in scans:         # [target, source]
                    if payload is not None:
                        points, stamp_ns, frame_id, fine = payload
                        scan = Scan(points, stamp_ns, frame_id)
                        if fine is not None and pipe.refiner is not None:   # tracking's voxels
                            scan.geometry = pipe.refiner.preprocess_downsampled(*fine)
                        cache[key] = scan
                    cache.move_to_end(key)
                    frames.append(Frame(key[1], cache[key], np.eye(4), np.zeros((6, 6))))
                while len(cache) > spec.cache_scans:
                    cache.popitem(last=False)
                job = PairJob(0, frames[1], frames[0], prior, None, heading)
                t0 = time.perf_counter()
                est = lite(lane.register(job))
                # the scans' intake (their GICP preprocessing from the tracking lane's cloud)
                est.network_split["intake_ms"] = (t0 - t_in) * 1e3
                _send(conn, ("result", job_id, est, (time.perf_counter() - t0) * 1e3))
            elif kind == "refine_config":
                pipe.set_refine_config(replace(msg[1], threads=pipe.refiner.cfg.threads)
                                       if pipe.refiner is not None else msg[1])
            elif kind == "sensor":
                _, geometry, mount = msg
                line = reg.adapt_to(geometry if geometry is not None else reg.lidar
                                    or reg.trained_sensor, mount)
                pipe.set_mount(mount)
                cache.clear()
                _send(conn, ("log", line, reg.backend))
            elif kind == "clear":
                cache.clear()
        except Exception as exc:  # noqa: BLE001 - one bad job must not end the lane
            if kind == "job":
                from .lanes import failed_estimate
                _send(conn, ("result", msg[1], failed_estimate(
                    f"network lane failed: {type(exc).__name__}: {exc}"), 0.0))
            else:
                _send(conn, ("log", f"network lane: {kind} failed: {type(exc).__name__}: {exc}",
                             None))


# ------------------------------------------------------------------------------ this side
class LaneProcess:
    """The network lane in its own process (see the module docstring).

    Args:
        spec: what the process builds.
        on_result: ``on_result(job, estimate, lane_ms)`` for every answered job, from this
            object's feeder thread (``lane_ms``: from sending the job to its answer).
        on_log: ``on_log(level, line)`` for the process's messages (backend changes, errors).
    Raises:
        LaneError: from :meth:`wait_ready` when the process failed to build.

    Attributes:
        offered, dropped, answered: jobs offered, replaced by a newer one before they were
            sent (latest wins), and answered.
    """

    def __init__(self, spec: LaneSpec,
                 on_result: Callable[[PairJob, Any, float], None],
                 on_log: Optional[Callable[[int, str], None]] = None):
        import socket
        import subprocess
        import sys
        from multiprocessing.connection import Connection

        self.spec = spec
        self._on_result = on_result
        self._on_log = on_log or (lambda level, line: log.log(level, line))
        # A fresh interpreter (no forked DDS or OpenMP state), started as this module, not by
        # multiprocessing's spawn, which would import the caller's main script again.
        ours, theirs = socket.socketpair()
        self._proc = subprocess.Popen(
            [sys.executable, "-m", __name__, str(theirs.fileno())], pass_fds=(theirs.fileno(),))
        theirs.close()
        self._conn = Connection(ours.detach())
        _send(self._conn, ("spec", spec))
        self._cond = threading.Condition()
        self._job: Optional[PairJob] = None
        self._controls: Deque[tuple] = deque()
        self._sent: "OrderedDict[ScanKey, None]" = OrderedDict()   # mirror of the child cache
        self._stop = False
        self._ready = threading.Event()
        self.info: Dict[str, Any] = {}
        self.error: Optional[str] = None
        self.offered = self.dropped = self.answered = 0
        self.busy = False
        self._next_id = 0
        self._thread = threading.Thread(target=self._feed, name="regformer-lane-feeder",
                                        daemon=True)
        self._thread.start()

    # ---------------------------------------------------------------- public
    @property
    def alive(self) -> bool:
        return self.error is None and self._proc.poll() is None

    def wait_ready(self, timeout: Optional[float] = None) -> Dict[str, Any]:
        """Block until the network is loaded and warmed up -> its info (weights, trained,
        backend, device, notes). Raises LaneError when it failed or ``timeout`` passed."""
        if not self._ready.wait(timeout):
            raise LaneError(f"the network lane did not start within {timeout:g} s")
        if self.error is not None and not self.info:
            raise LaneError(f"the network lane failed to start: {self.error}")
        return self.info

    @property
    def ready(self) -> bool:
        return self._ready.is_set() and bool(self.info)

    def offer(self, job: PairJob) -> Optional[PairJob]:
        """Hand a job over (never blocks): it replaces a job not yet sent, which is returned
        (dropped: latest wins)."""
        with self._cond:
            dropped, self._job = self._job, job
            self.offered += 1
            if dropped is not None:
                self.dropped += 1
            self._cond.notify()
        return dropped

    def set_refine_config(self, config: RefineConfig) -> None:
        """Live GICP settings, from the next job on."""
        self._control(("refine_config", config))

    def set_sensor(self, geometry: Any, mount: Optional[np.ndarray]) -> None:
        """The detected LiDAR geometry (None: keep the network's) and the mount rotation the
        scans are levelled by; answered with an ``on_log`` line."""
        self._control(("sensor", geometry, None if mount is None else np.array(mount)))

    def clear(self) -> None:
        """Forget a pending job and the scans the child holds (the odometry's reset)."""
        with self._cond:
            self._job = None
            self._controls.append(("clear",))
            self._cond.notify()

    def close(self, timeout: float = 5.0) -> None:
        """Stop the process (a pending job is dropped)."""
        with self._cond:
            self._stop = True
            self._cond.notify()
        self._thread.join(timeout)
        try:
            _send(self._conn, ("stop",))
        except (OSError, ValueError):
            pass
        try:
            self._proc.wait(timeout)
        except Exception:  # noqa: BLE001 - subprocess.TimeoutExpired: it did not stop
            self._proc.terminate()
            try:
                self._proc.wait(timeout)
            except Exception:  # noqa: BLE001
                self._proc.kill()
        self._conn.close()

    # ---------------------------------------------------------------- feeder thread
    def _control(self, msg: tuple) -> None:
        with self._cond:
            self._controls.append(msg)
            self._cond.notify()

    def _feed(self) -> None:
        try:
            self._handshake()
            while True:
                with self._cond:
                    while not (self._stop or self._controls or self._job is not None):
                        self._cond.wait(0.1)
                        if not (self._stop or self._controls or self._job is not None):
                            self._drain()          # log lines of earlier controls
                    if self._stop:
                        return
                    controls = list(self._controls)
                    self._controls.clear()
                    job, self._job = self._job, None
                for msg in controls:
                    if msg[0] in ("clear", "sensor"):
                        self._sent.clear()         # the child forgets its scans too
                    _send(self._conn, msg)
                if job is not None:
                    t0 = time.monotonic()
                    self._run(job)
                    self._rest(time.monotonic() - t0)
        except (EOFError, OSError, BrokenPipeError) as exc:
            if not self._stop:
                self.error = f"the network lane's process stopped ({type(exc).__name__})"
                self._on_log(logging.ERROR, self.error + ": the odometry goes on without "
                                                         "network poses")
        finally:
            self._ready.set()

    def _rest(self, worked_s: float) -> None:
        """``duty`` < 1: wait (worked_s (1 / duty - 1)) before the next job, or until close."""
        duty = self.spec.duty
        if duty >= 1.0:
            return
        until = time.monotonic() + worked_s * (1.0 / max(duty, 1e-3) - 1.0)
        with self._cond:
            while not self._stop and time.monotonic() < until:
                self._cond.wait(until - time.monotonic())

    def _handshake(self) -> None:
        while True:
            if self._conn.poll(0.2):
                kind, payload = _recv(self._conn)
                if kind == "ready":
                    self.info = payload
                else:
                    self.error = payload
                    self._on_log(logging.ERROR, f"the network lane failed to start: {payload}")
                self._ready.set()
                if kind != "ready":
                    raise EOFError
                return
            if self._proc.poll() is not None:
                self.error = f"the network lane's process exited ({self._proc.returncode})"
                self._ready.set()
                raise EOFError
            with self._cond:
                if self._stop:
                    raise EOFError

    def _drain(self) -> None:
        while self._conn.poll(0):
            self._dispatch(_recv(self._conn))

    def _dispatch(self, msg: tuple) -> Optional[tuple]:
        if msg[0] == "log":
            _, line, backend = msg
            if backend is not None:
                self.info["backend"] = backend
            self._on_log(logging.INFO, line)
            return None
        return msg

    def _run(self, job: PairJob, resend: bool = False) -> None:
        if resend:
            self._sent.clear()
        scans: List[Tuple[ScanKey, Any]] = []
        for f in (job.target, job.source):
            key = (job.epoch, f.index, f.scan.revision)
            if key in self._sent:
                self._sent.move_to_end(key)
                scans.append((key, None))
            else:
                s = f.scan
                self._sent[key] = None
                g = s.geometry
                fine = None if g is None else (g.fine_xyz, g.channel_spacing)
                scans.append((key, (np.ascontiguousarray(s.points, dtype=np.float32),
                                    int(s.stamp_ns), str(s.frame_id), fine)))
        while len(self._sent) > self.spec.cache_scans:
            self._sent.popitem(last=False)
        self._next_id += 1
        job_id = self._next_id
        self.busy = True
        t0 = time.perf_counter()
        _send(self._conn, ("job", job_id, scans, np.asarray(job.prior, dtype=np.float64),
                           float(job.heading_deg)))
        while True:
            msg = self._dispatch(_recv(self._conn))
            if msg is not None and msg[0] == "missing" and msg[1] == job_id and not resend:
                self._run(job, resend=True)
                return
            if msg is not None and msg[0] == "result" and msg[1] == job_id:
                break
        self.busy = False
        self.answered += 1
        self._on_result(job, msg[2], (time.perf_counter() - t0) * 1e3)


if __name__ == "__main__":      # the lane's process (LaneProcess starts it): fd of its socket
    import sys as _sys
    from multiprocessing.connection import Connection as _Connection

    _conn = _Connection(int(_sys.argv[1]))
    _kind, _spec = _recv(_conn)
    _child_main(_conn, _spec)
