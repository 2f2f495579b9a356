"""The node's counters and latency window (thread-safe), reported in its periodic log line and
on its statistics topic: the tracking lane's scans and the network lane's gap pairs.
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
        latency_ms_mean / _median / _max: receive -> odometry published, over the window.
        latency_ms_median_total: the same median over the last 10,000 processed scans.
        registration_ms_mean / _max: the tracking lane's registration time per scan, over the
            window.
        drop_rate: dropped / received over all time (0 when nothing was received).
        pairs_offered, pairs_answered, pairs_published, pairs_dropped: gap pairs handed to the
            network lane, answered by it, published as verified relative poses, and replaced
            by a newer pair before the lane took them (totals).
        window_pairs_offered, window_pairs_answered: the same two over the window.
        pair_lag_ms_median: the newer scan's arrival -> its pair's relative pose published,
            median over the window; lane_ms_median: the lane's own time per pair.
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
    pairs_offered: int = 0
    pairs_answered: int = 0
    pairs_published: int = 0
    pairs_dropped: int = 0
    window_pairs_offered: int = 0
    window_pairs_answered: int = 0
    pair_lag_ms_median: float = 0.0
    lane_ms_median: float = 0.0

    @property
    def drop_rate(self) -> float:
        return self.dropped / self.received if self.received else 0.0

    @property
    def pair_share(self) -> float:
        """Share of the gap pairs the network lane answered, over the window (over all time
        while the window saw none)."""
        if self.window_pairs_offered:
            return self.window_pairs_answered / self.window_pairs_offered
        return self.pairs_answered / self.pairs_offered if self.pairs_offered else 0.0

    def summary(self) -> str:
        """One log line."""
        rej = ", ".join(f"{k} {v}" for k, v in sorted(self.rejected_by_kind.items()) if v)
        pairs = (f"; network lane: {self.window_pairs_answered} of "
                 f"{self.window_pairs_offered} gap pairs ({100 * self.pair_share:.0f} %), lag "
                 f"median {self.pair_lag_ms_median:.0f} ms" if self.pairs_offered else "")
        return (f"{self.window_processed} scans in {self.window_s:.1f} s; latency mean "
                f"{self.latency_ms_mean:.1f} ms median {self.latency_ms_median:.1f} ms max "
                f"{self.latency_ms_max:.1f} ms (tracking "
                f"{self.registration_ms_mean:.1f} ms){pairs}; totals: received "
                f"{self.received}, processed {self.processed}, dropped {self.dropped} "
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
        self.pairs_offered = self.pairs_answered = self.pairs_published = 0
        self.pairs_dropped = 0
        self._w_offered = self._w_answered = 0
        self._lag: List[float] = []
        self._lane: List[float] = []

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

    def add_pair_offered(self, dropped: bool = False) -> None:
        """A gap pair handed to the network lane (``dropped``: it replaced one not taken)."""
        with self._lock:
            self.pairs_offered += 1
            self._w_offered += 1
            self.pairs_dropped += int(dropped)

    def add_pair(self, lag_ms: float, lane_ms: float, published: bool) -> None:
        """A gap pair the network lane answered."""
        with self._lock:
            self.pairs_answered += 1
            self._w_answered += 1
            self.pairs_published += int(published)
            self._lag.append(float(lag_ms))
            self._lane.append(float(lane_ms))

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
                                         if self._lat_total else 0.0),
                pairs_offered=self.pairs_offered, pairs_answered=self.pairs_answered,
                pairs_published=self.pairs_published, pairs_dropped=self.pairs_dropped,
                window_pairs_offered=self._w_offered, window_pairs_answered=self._w_answered,
                pair_lag_ms_median=float(np.median(self._lag)) if self._lag else 0.0,
                lane_ms_median=float(np.median(self._lane)) if self._lane else 0.0)
            if reset_window:
                self._window_start = now
                self._w_received = self._w_processed = self._w_dropped = 0
                self._w_offered = self._w_answered = 0
                self._lat, self._reg, self._lag, self._lane = [], [], [], []
            return snap
