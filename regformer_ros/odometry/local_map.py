"""The tracking lane's local map: recent verified scans, against which each new scan is
aligned (as KISS-ICP tracks against its map).

``StreamMap`` is owned by ``odometry.Odometry`` and is the one place the map changes:

- ``align``: a scan's fine cloud aligned against the map from its predicted pose (VGICP);
- ``insert``: a verified scan enters the map at its pose;
- ``restart`` (re-anchoring at a candidate anchor), ``rebuild`` (the held scans deskewed
  again) and ``clear``.

The voxel map itself is ``registration.refine.LocalMap`` (small_gicp's incremental Gaussian
voxel map); whether there is one is the pipeline's odometry mode (``RegistrationPipeline(
odometry="local_map")``, the default; ``"pairs"`` and plain register functions keep none, and
then every method here is a no-op and ``align`` says "none").
"""
from __future__ import annotations

from typing import Any, Iterable, Tuple

import numpy as np

from ..registration.pipeline import InsufficientPointsError, Scan
from ..registration.refine import LocalMap, MapAlignment

__all__ = ["StreamMap"]


class StreamMap:
    """The local map of one odometry stream (see the module docstring).

    Args:
        pipeline: the odometry's pipeline: a ``RegistrationPipeline`` in odometry mode
            "local_map" gets a map (its ``refine_config``, re-read at every use so that live
            changes apply; its ``preprocess``); anything else none.

    Attributes:
        n_aligned: scans aligned against the map since the last ``clear``.
        n_restarts: restarts since the last ``clear``.
    """

    def __init__(self, pipeline: Any):
        self._pipe = pipeline
        self._map = None
        if getattr(pipeline, "odometry_mode", None) == "local_map":
            self._map = LocalMap(pipeline.refine_config)
        self.n_aligned = 0
        self.n_restarts = 0

    @property
    def enabled(self) -> bool:
        return self._map is not None

    def __len__(self) -> int:
        """Scans inserted since the last restart (0 without a map)."""
        return 0 if self._map is None else len(self._map)

    def _sync_config(self) -> None:
        self._map.cfg = self._pipe.refine_config

    def clear(self) -> None:
        """Forget every scan and the counters (the odometry's reset)."""
        self.n_aligned = self.n_restarts = 0
        self.rebuild(())

    def restart(self, scans: Iterable[Tuple[Scan, np.ndarray]]) -> None:
        """Start over from ``scans`` [(scan, (4, 4) odom pose)] (re-anchoring at a candidate
        anchor, after a jump)."""
        self.n_restarts += 1
        self.rebuild(scans)

    def rebuild(self, scans: Iterable[Tuple[Scan, np.ndarray]]) -> None:
        """The map from these scans only (the held scans after their points moved)."""
        if self._map is None:
            return
        self._sync_config()
        self._map.reset()
        for scan, pose in scans:
            self.insert(scan, pose)

    def align(self, scan: Scan, guess: np.ndarray) -> MapAlignment:
        """The scan's fine cloud (preprocessed here if it was not) aligned against the map
        from ``guess`` (4, 4 odom pose). Outcome "none" without a map.

        Raises:
            InsufficientPointsError: the scan is too sparse for GICP.
        """
        if self._map is None:
            return MapAlignment(np.asarray(guess, dtype=np.float64), "none")
        self._sync_config()
        self._pipe.preprocess(scan, coarse=False)
        out = self._map.align(scan.geometry, guess)
        if out.outcome == "aligned":
            self.n_aligned += 1
        return out

    def insert(self, scan: Scan, pose: np.ndarray) -> None:
        """A verified scan at its odom pose (4, 4); a scan too sparse for GICP stays out."""
        if self._map is None:
            return
        self._sync_config()
        try:
            self._pipe.preprocess(scan, coarse=False)
        except InsufficientPointsError:
            return
        self._map.insert(scan.geometry, pose)
