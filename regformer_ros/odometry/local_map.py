"""The odometry's local map: recent verified scans, and the verified correction of each new
verified pair against them (as KISS-ICP refines against its map).

``StreamMap`` is owned by ``odometry.Odometry`` and is the one place the map changes:

- ``correct``: refine a verified pair estimate against the map; the map's correction is then
  verified like a pair, against the pair's own target scan (the map can be wrong too), and
  refused when it fails or moves farther than the trusted correction;
- ``insert``: a verified scan enters the map, unless its correction was just refused; after
  ``MAP_RESTART_REFUSALS`` refusals in a row the map restarts from the newest scan (the pairs
  agree with each other, not with the map);
- ``restart`` (re-anchoring), ``rebuild`` (the held scans deskewed again) and ``clear``.

The voxel map itself is ``registration.refine.LocalMap`` (small_gicp's incremental Gaussian
voxel map); whether there is one is the pipeline's odometry mode (``RegistrationPipeline(
odometry="local_map")``, the default; ``"pairs"`` and plain register functions keep none, and
then every method here is a no-op).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterable, Tuple

import numpy as np

from ..geometry import invert_transform
from ..registration.pipeline import InsufficientPointsError, Scan
from ..registration.refine import LocalMap

__all__ = ["MAP_RESTART_REFUSALS", "MapCorrection", "StreamMap"]

#: After this many verified pairs in a row whose map correction was refused, the local map
#: restarts from the newest scan (the pairs agree with each other, not with the map).
MAP_RESTART_REFUSALS = 3


@dataclass
class MapCorrection:
    """What the map made of one verified pair estimate.

    Attributes:
        transform: (4, 4) T_ts to publish: the map-refined motion when ``outcome`` is
            "refined", else the pair estimate.
        pair: (4, 4) the pair estimate it started from.
        outcome: "refined", "refused" (diverged, moved too far, or failed verification: the
            pair estimate is kept and the scan stays out of the map) or "empty" (no map, an
            empty one, or a scan without GICP geometry).
    """

    transform: np.ndarray
    pair: np.ndarray
    outcome: str

    @property
    def refined(self) -> bool:
        return self.outcome == "refined"


class StreamMap:
    """The local map of one odometry stream (see the module docstring).

    Args:
        pipeline: the odometry's pipeline: a ``RegistrationPipeline`` in odometry mode
            "local_map" gets a map (its ``refine_config``, re-read at every use so that live
            changes apply; its ``preprocess`` and ``verify``); anything else none.

    Attributes:
        n_refined, n_refused: pair estimates refined against the map, and corrections
            refused, since the last ``clear``.
    """

    def __init__(self, pipeline: Any):
        self._pipe = pipeline
        self._map = None
        if getattr(pipeline, "odometry_mode", None) == "local_map":
            self._map = LocalMap(pipeline.refine_config)
        self.n_refined = 0
        self.n_refused = 0
        self._refusals = 0            # corrections refused in a row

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
        self.n_refined = self.n_refused = 0
        self.restart(())

    def restart(self, scans: Iterable[Tuple[Scan, np.ndarray]]) -> None:
        """Start over from ``scans`` [(scan, (4, 4) odom pose)] (re-anchoring, or the map
        refused too often): the refusal count starts over too."""
        self._refusals = 0
        self.rebuild(scans)

    def rebuild(self, scans: Iterable[Tuple[Scan, np.ndarray]]) -> None:
        """The same held scans again after their points moved (deskewed): the refusal count
        carries on."""
        if self._map is None:
            return
        self._sync_config()
        self._map.reset()
        for scan, pose in scans:
            self._add(scan, pose)

    def _add(self, scan: Scan, pose: np.ndarray) -> None:
        """Insert a scan at its odom pose, preprocessing it if it was not yet (it is the next
        pair's target anyway); a scan too sparse for GICP stays out."""
        try:
            self._pipe.preprocess(scan)
        except InsufficientPointsError:
            return
        self._map.insert(scan.geometry, pose)

    def correct(self, scan: Scan, target: Any, T: np.ndarray) -> MapCorrection:
        """Refine the verified pair estimate T (4, 4, target -> scan) against the map.

        Args:
            scan: the new scan (its GICP geometry, deskewed as it will be inserted).
            target: the pair's target ``odometry.Frame`` (its odom pose and scan).
        """
        if self._map is None or scan.geometry is None:
            return MapCorrection(T, T, "empty")
        self._sync_config()
        refined, outcome = self._map.align(scan.geometry, target.pose_lidar @ T)
        if outcome == "refined":
            T_map = invert_transform(target.pose_lidar) @ refined
            if self._pipe.verify(scan, target.scan, T_map):
                outcome = "refused"
            else:
                self.n_refined += 1
                self._refusals = 0
                return MapCorrection(T_map, T, outcome)
        if outcome == "refused":
            self.n_refused += 1
            self._refusals += 1
        return MapCorrection(T, T, outcome)

    def insert(self, scan: Scan, pose: np.ndarray) -> None:
        """A verified scan at its odom pose (4, 4): into the map, unless its correction was
        refused (then the map restarts from it after ``MAP_RESTART_REFUSALS`` in a row)."""
        if self._map is None:
            return
        self._sync_config()
        if self._refusals == 0:
            self._add(scan, pose)
        elif self._refusals >= MAP_RESTART_REFUSALS:
            self.restart([(scan, pose)])
