"""The node's counters and latency window (thread-safe), reported in its periodic log line and
on its statistics topic.
"""
from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Callable, Deque, Dict, List, Optional

import numpy as np

from .odometry import REJECT_KINDS


@dataclass
class StatsSnapshot:
    """Counters since start (totals) and timings over the last window.

    Attributes:
        received: scans that reached the node and decoded (before the drop policy).
        processed: scans the odometry accepted (each produced outputs).
        dropped: scans discarded unprocessed by the latest-wins policy.
        rejected: total rejected scans; ``rejected_by_kind`` per kind (bad input, stamps ...).
        window_s: length of the window the timings cover.
        window_processed, window_dropped, window_received: counts inside the window.
        latency_ms_mean / _median / _max: receive -> outputs published, over the window.
        latency_ms_median_total: the same median over the last 10,000 processed scans.
        registration_ms_mean / _max: network time per pair, over the window.
        drop_rate: dropped / received over all time (0 when nothing was received).
    """

    received: int
    processed: int
    dropped: int
    rejected: int
    rejected_by_kind: Dict[str, int]
    window_s: float
    window_received: int
    window_processed: int
    window_dropped: int
    latency_ms_mean: float
    latency_ms_max: float
    registration_ms_mean: float
    registration_ms_max: float
    latency_ms_median: float = 0.0
    latency_ms_median_total: float = 0.0

    @property
    def drop_rate(self) -> float:
        return self.dropped / self.received if self.received else 0.0

    def summary(self) -> str:
        """One log line."""
        rej = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected_by_kind.items()) if v)
        return (f"{self.window_processed} scans in {self.window_s:.1f} s; latency mean "
                f"{self.latency_ms_mean:.1f} ms median {self.latency_ms_median:.1f} ms max "
                f"{self.latency_ms_max:.1f} ms (network "
                f"{self.registration_ms_mean:.1f} ms); totals: received {self.received}, "
                f"processed {self.processed}, dropped {self.dropped} "
                f"({100 * self.drop_rate:.1f}%), rejected {self.rejected}"
                + (f" ({rej})" if rej else ""))


class Stats:
    """Thread-safe counters and latency window for the node's reports."""

    def __init__(self, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self._lock = threading.Lock()
        self.received = 0
        self.processed = 0
        self.dropped = 0
        self.rejected: Dict[str, int] = {k: 0 for k in REJECT_KINDS}
        self._window_start = clock()
        self._w_received = self._w_processed = self._w_dropped = 0
        self._lat: List[float] = []
        self._reg: List[float] = []
        self._lat_total: Deque[float] = deque(maxlen=10_000)

    def add_received(self, n: int = 1) -> None:
        with self._lock:
            self.received += n
            self._w_received += n

    def add_dropped(self, n: int = 1) -> None:
        with self._lock:
            self.dropped += n
            self._w_dropped += n

    def add_rejected(self, kind: str) -> None:
        with self._lock:
            self.rejected[kind] = self.rejected.get(kind, 0) + 1

    def add_processed(self, latency_ms: float, registration_ms: Optional[float] = None) -> None:
        with self._lock:
            self.processed += 1
            self._w_processed += 1
            self._lat.append(float(latency_ms))
            self._lat_total.append(float(latency_ms))
            if registration_ms is not None:
                self._reg.append(float(registration_ms))

    def snapshot(self, reset_window: bool = True) -> StatsSnapshot:
        with self._lock:
            now = self._clock()
            lat, reg = self._lat, self._reg
            snap = StatsSnapshot(
                received=self.received, processed=self.processed, dropped=self.dropped,
                rejected=sum(self.rejected.values()), rejected_by_kind=dict(self.rejected),
                window_s=now - self._window_start, window_received=self._w_received,
                window_processed=self._w_processed, window_dropped=self._w_dropped,
                latency_ms_mean=float(np.mean(lat)) if lat else 0.0,
                latency_ms_max=float(np.max(lat)) if lat else 0.0,
                registration_ms_mean=float(np.mean(reg)) if reg else 0.0,
                registration_ms_max=float(np.max(reg)) if reg else 0.0,
                latency_ms_median=float(np.median(lat)) if lat else 0.0,
                latency_ms_median_total=(float(np.median(self._lat_total))
                                         if self._lat_total else 0.0))
            if reset_window:
                self._window_start = now
                self._w_received = self._w_processed = self._w_dropped = 0
                self._lat, self._reg = [], []
            return snap
