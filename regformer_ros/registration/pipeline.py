"""The registration pipeline: the network proposes, geometry refines and verifies.

    pipe = RegistrationPipeline(Registrar.load())          # refine="gicp" by default
    a, b = pipe.admit(points_a), pipe.admit(points_b)      # clean once -> Scan
    est = pipe.register(b, a)                              # T_ts mapping b into a's frame
    est.accepted, est.transform, est.covariance, est.levels

Stages, as KISS-ICP's ``register_frame`` reads top to bottom::

    admit(points)              -> Scan      clean once (finite, non-zero, in range)
    propose(source, target)    -> seeds     network levels 0-3, the caller's prior
                                            (constant velocity in odometry), the identity
    refine(seeds)              -> candidates  coarse-to-fine GICP (registration.refine)
    verify(candidates)         -> estimate | reject, with a 6 x 6 covariance

A :class:`Scan` carries what was computed from it (its network encoding, its GICP
preprocessing), so in odometry each scan is encoded and preprocessed once, first as a source,
then reused as a target. With ``refine="none"`` the network's level-0 estimate is the result
(always "accepted": nothing verifies it; no covariance).

This module imports neither torch nor rclpy: the network comes in as a ``Registrar``.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np

from ..protocol import MAX_POINT_RANGE_M
from .refine import REFINE_MODES, GeometricRefiner, RefineConfig, RefineResult

__all__ = [
    "InsufficientPointsError",
    "clean_points",
    "Scan",
    "PairEstimate",
    "RegistrationPipeline",
    "FunctionPipeline",
    "SEED_KINDS",
]

#: Proposal kinds a pipeline may use (``seeds``): network levels, the caller's prior, identity.
SEED_KINDS = ("network", "prior", "identity")
#: How the tracking lane registers each scan (``odometry.Odometry``): "local_map" against a
#: local map of recent verified scans (VGICP, default); "pairs" against the previous
#: verified scan (GICP coarse to fine from the prediction and the identity).
ODOMETRY_MODES = ("local_map", "pairs")


class InsufficientPointsError(ValueError):
    """A scan holds too few usable points to register."""


def clean_points(points: Any, min_points: int = 1, name: str = "scan",
                 max_range: float = MAX_POINT_RANGE_M, return_mask: bool = False) -> Any:
    """(N, 3+) array-like -> (N', 3) float32 of finite, non-zero points within ``max_range``
    (and, with ``return_mask``, the (N,) bool mask of the kept rows).

    Raises:
        ValueError: not an (N, 3+) array.
        InsufficientPointsError: fewer than ``min_points`` usable points remain.
    """
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise ValueError(f"{name}: expected an (N, 3) or (N, 4) array, got shape {pts.shape}")
    with np.errstate(over="ignore", invalid="ignore"):
        xyz = pts[:, :3].astype(np.float32, copy=False)
        x64 = xyz.astype(np.float64)
        # a float32 squared cannot overflow float64, so r2 is finite exactly when every
        # coordinate is: NaN and inf fail the range test below on their own
        r2 = np.einsum("ij,ij->i", x64, x64)
        ok = (r2 > 0) & (r2 < max_range ** 2)
    if not ok.all():
        xyz = xyz[ok]
    if len(xyz) < min_points:
        far = int((np.isfinite(r2) & (r2 >= max_range ** 2)).sum())
        why = f" ({far} beyond {max_range:g} m)" if far else ""
        raise InsufficientPointsError(
            f"{name}: {len(xyz)} usable points{why}, fewer than min_points={min_points}")
    xyz = np.ascontiguousarray(xyz)
    return (xyz, ok) if return_mask else xyz


@dataclass
class Scan:
    """A scan admitted once, with what was computed from it.

    Attributes:
        points: (N, 3) float32 cleaned points in the LiDAR frame.
        stamp_ns: header stamp, integer nanoseconds (0 when unknown).
        frame_id: header frame id.
        times: (N,) float64 per-point times, seconds from the stamp (None when the driver
            sent none); odometry deskews the points with them before registration (and, with
            deskew_passes 2, again before the local-map refinement).
        deskewed: True once the points were motion-compensated (to mid-sweep).
        raw_points: (N, 3) the points as measured, kept once deskewed (for a second pass).
        to_stamp: (4, 4) from the frame the points are expressed in to the sensor frame at
            the stamp (None: the same frame). Deskewed scans are expressed at mid-sweep,
            which keeps velocity errors out of the scan's estimated pose.
        encoding: the network's encoder outputs (None until first needed).
        encoded_heading: the registrar's heading the encoding was made at (degrees).
        encoded_sensor: the registrar's projection geometry it was made with (a
            ``SensorConfig``): one geometry per pair, re-encoded when it changes.
        geometry: the GICP preprocessing, a ``refine.GeoCloud`` (None until first needed).
        revision: counts the changes of ``points`` (deskewing): what was computed elsewhere
            from an older revision (the network lane's own process) is stale.
    """

    points: np.ndarray
    stamp_ns: int = 0
    frame_id: str = ""
    encoding: Optional[list] = None
    encoded_heading: float = 0.0
    encoded_sensor: Any = None
    geometry: Any = None
    times: Optional[np.ndarray] = None
    deskewed: bool = False
    raw_points: Optional[np.ndarray] = None
    to_stamp: Optional[np.ndarray] = None
    revision: int = 0

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass
class PairEstimate:
    """The pipeline's answer for one pair (source = newer scan, target = older scan).

    Attributes:
        transform: (4, 4) float64 T_ts, p_target = R p_source + t (the selected estimate; when
            rejected, the best hypothesis, which must not be used as a pose).
        accepted: True when verified (always True with refine "none").
        reason: why the pair was rejected ("" when accepted).
        covariance: (6, 6) covariance of transform in ROS order (x y z rotX rotY rotZ), as a
            perturbation in the target frame (p' = p + dp, R' = exp(dtheta) R); None when
            there is none (refine "none", or rejected).
        levels: (4, 4, 4) the network's estimates of levels 3, 2, 1, 0 (None without network).
        seed: name of the proposal the selected estimate came from ("net0" = level 0, "prior",
            "identity"; "network" with refine "none").
        score: the verification score (structure inlier fraction; NaN with refine "none").
        network_ms, preprocess_ms, refine_ms: time spent in this call on each stage.
        network_split: the network's time split into "projection_ms", "encoder_ms" (scans
            encoded in this call; 0 when both encodings were cached) and "pair_ms" (BAT,
            pose head and refinement levels).
        refine: the full ``refine.RefineResult`` (None with refine "none").
        extra: whatever a custom registration function returned (``FunctionPipeline``).
        kind: what refused it (``refine.REFUSAL_KINDS``; "" when accepted).
        refused_covariance: (6, 6) the Hessian's covariance of the refused estimate (target
            frame, as ``covariance``), None when accepted or singular: what odometry fuses
            with the tracked chain when the refusal says the scans alone cannot tell.
        weak_axis: (3,) unit vector in the target frame, the least constrained translation
            direction of the selected estimate's inlier surface (None without one).
    """

    transform: np.ndarray
    accepted: bool = True
    reason: str = ""
    covariance: Optional[np.ndarray] = None
    levels: Optional[np.ndarray] = None
    seed: str = "network"
    score: float = float("nan")
    network_ms: float = 0.0
    preprocess_ms: float = 0.0
    refine_ms: float = 0.0
    refine: Optional[RefineResult] = None
    extra: Any = None
    network_split: Dict[str, float] = field(default_factory=dict)
    kind: str = ""
    refused_covariance: Optional[np.ndarray] = None
    weak_axis: Optional[np.ndarray] = None

    @property
    def elapsed_ms(self) -> float:
        return self.network_ms + self.preprocess_ms + self.refine_ms


class RegistrationPipeline:
    """Propose (network, prior, identity) -> refine (GICP) -> verify, over :class:`Scan` s.

    Args:
        registrar: a ``registration.registrar.Registrar`` (the network), or None for a
            geometry-only pipeline (then ``seeds`` must not need the network).
        refine: "gicp" (default) or "none" (the network's level 0 is the result).
        refine_config: settings of the geometric stage.
        seeds: which proposals to refine, from SEED_KINDS; default all three.
        min_points: scans with fewer usable points are refused by :meth:`admit` (default: the
            registrar's, else 100).
        odometry: "local_map" (default) or "pairs"; see ODOMETRY_MODES. Used by
            ``odometry.Odometry`` only (pair registration is the same either way); with refine
            "none" there is no map.
    """

    def __init__(self, registrar: Any = None, refine: str = "gicp",
                 refine_config: RefineConfig = RefineConfig(),
                 seeds: Sequence[str] = SEED_KINDS, min_points: Optional[int] = None,
                 odometry: str = "local_map"):
        if refine not in REFINE_MODES:
            raise ValueError(f"refine must be one of {', '.join(REFINE_MODES)}, got {refine!r}")
        seeds = tuple(seeds)
        bad = [s for s in seeds if s not in SEED_KINDS]
        if bad or not seeds:
            raise ValueError(f"seeds must be a non-empty subset of {', '.join(SEED_KINDS)}, "
                             f"got {', '.join(seeds) or 'nothing'}")
        if registrar is None and (refine == "none" or "network" in seeds):
            raise ValueError("a pipeline without a network needs refine gicp and seeds "
                             "without 'network'")
        self.registrar = registrar
        self.mode = refine
        self.seeds = seeds
        if odometry not in ODOMETRY_MODES:
            raise ValueError(f"odometry must be one of {', '.join(ODOMETRY_MODES)}, got "
                             f"{odometry!r}")
        self.refiner = GeometricRefiner(refine_config) if refine == "gicp" else None
        #: "local_map": the odometry over this pipeline keeps a local map
        #: (``odometry.local_map.StreamMap``, owned by the odometry); "pairs": none
        self.odometry_mode = odometry if refine == "gicp" else "pairs"
        if min_points is None:
            min_points = getattr(registrar, "min_points", 100)
        self.min_points = int(min_points)
        #: (3, 3) LiDAR -> level frame rotation applied by :meth:`admit` (None: none)
        self.mount_rotation: Optional[np.ndarray] = None

    def set_mount(self, rotation: Optional[np.ndarray]) -> None:
        """Register in the level frame: ``admit`` rotates every scan by ``rotation`` (3, 3),
        the LiDAR's orientation on a z-up base (the extrinsic's rotation), before anything
        else sees it, so that the structure test (walls: |n_z| < 0.7), the horizontal crop,
        the free-space image and the network's image all see a level, upright scan; poses
        are then those of the level frame (``odometry.Odometry`` conjugates them with the
        extrinsic's translation only). None or the identity: the LiDAR frame as it is."""
        if rotation is None or np.allclose(rotation, np.eye(3), atol=1e-9):
            self.mount_rotation = None
            return
        R = np.asarray(rotation, dtype=np.float64)
        if R.shape != (3, 3) or not np.allclose(R @ R.T, np.eye(3), atol=1e-6) \
                or np.linalg.det(R) < 0:
            raise ValueError("mount rotation must be a (3, 3) rotation matrix")
        self.mount_rotation = R

    def set_refine_config(self, config: RefineConfig) -> None:
        """Replace the geometric stage's settings (the node's live parameters). Scans keep
        their preprocessing, so settings of the preprocessing itself (voxels, ranges) must
        not change here: only what verification and refinement read per pair."""
        if self.refiner is not None:
            self.refiner.cfg = config       # an odometry's local map reads it at every use

    @property
    def refine_config(self) -> Optional[RefineConfig]:
        return self.refiner.cfg if self.refiner is not None else None

    def describe(self, tracking: bool = True) -> str:
        """One line for logs: what proposes and what refines, and with ``tracking`` what an
        odometry over this pipeline tracks against (the network lane's pipeline tracks
        nothing: ``tracking=False``)."""
        if self.mode == "none":
            return "network only (refine none: estimates are not verified)"
        c = self.refiner.cfg
        polish = f" then {c.polish_max_corr:g} m" if c.polish_max_corr > 0 else ""
        fine = f" then {c.map_fine_voxel:g} m" if c.map_fine_voxel > 0 else ""
        mapping = ("" if not tracking else
                   f"; tracking against a local map ({c.map_voxel:g} m voxels{fine}, last "
                   f"{c.map_horizon} scans)" if self.odometry_mode == "local_map" else
                   "; tracking against the previous scan")
        ring = (f" or {c.inlier_ring_share:g} of the channel gap" if c.inlier_ring_share > 0
                else "")
        return (f"proposals {'+'.join(self.seeds)} -> GICP {c.coarse_voxel:g} m voxels / "
                f"{c.coarse_max_corr:g} m, then {c.fine_voxel:g} m / {c.fine_max_corr:g} m"
                f"{polish} -> verify (structure inliers >= {c.min_structure_inliers:g} at "
                f"{c.inlier_distance:g} m{ring}, free space <= {c.max_free_space:g}, "
                f"slide gain <= {c.max_slide_gain:g}){mapping}")

    # ----------------------------------------------------------------------------- stages
    def admit(self, points: Any, stamp_ns: int = 0, frame_id: str = "",
              times: Optional[np.ndarray] = None) -> Scan:
        """Clean a scan once (and level it: :meth:`set_mount`) -> Scan. Raises ValueError
        (InsufficientPointsError) if unusable.

        ``times`` (N,) are per-point seconds from the stamp, aligned with ``points``.
        """
        xyz, ok = clean_points(points, self.min_points, return_mask=True)
        if self.mount_rotation is not None:
            xyz = (xyz @ self.mount_rotation.T.astype(np.float32)).astype(np.float32, copy=False)
        if times is not None:
            times = np.asarray(times, dtype=np.float64).reshape(-1)
            if len(times) != len(ok):
                raise ValueError(f"{len(times)} point times for {len(ok)} points")
            times = times[ok]
        return Scan(xyz, int(stamp_ns), str(frame_id), times=times)

    def _as_scan(self, s: Any, name: str) -> Scan:
        return s if isinstance(s, Scan) else Scan(clean_points(s, self.min_points, name))

    def _encode(self, scans: Sequence[Scan], split: Optional[Dict[str, float]] = None) -> float:
        """Encode the scans that have no encoding yet -> ms; ``split`` gets projection_ms and
        encoder_ms."""
        heading = float(getattr(self.registrar, "heading_deg", 0.0))
        sensor = getattr(self.registrar, "sensor", None)
        todo = [s for s in scans if s.encoding is None or s.encoded_heading != heading
                or s.encoded_sensor != sensor]
        if split is not None:
            split.update(projection_ms=0.0, encoder_ms=0.0)
        if not todo:
            return 0.0
        t0 = time.perf_counter()
        for s, enc in zip(todo, self.registrar.encode([s.points for s in todo])):
            s.encoding, s.encoded_heading, s.encoded_sensor = enc, heading, sensor
        if split is not None:
            timing = getattr(self.registrar, "timing", {})
            split.update(projection_ms=timing.get("projection_ms", 0.0),
                         encoder_ms=timing.get("encoder_ms", 0.0))
        return (time.perf_counter() - t0) * 1e3

    def preprocess(self, scan: Scan, coarse: bool = True) -> float:
        """The scan's GICP preprocessing (``scan.geometry``) when it has none -> ms.

        ``coarse`` False leaves out the coarse cloud (the tracking lane needs only the fine
        one; pair registration adds it when it needs it).

        Raises:
            InsufficientPointsError: too few points for GICP.
        """
        return self._preprocess((scan,), coarse)

    def _preprocess(self, scans: Sequence[Scan], coarse: bool = True) -> float:
        """GICP preprocessing of those of ``scans`` that have none (and their coarse cloud, with
        ``coarse``) -> ms (the one place a ``RefineError`` for too few points becomes an
        ``InsufficientPointsError``)."""
        from .refine import RefineError
        ms = 0.0
        for s in scans:
            try:
                if s.geometry is None:
                    s.geometry = self.refiner.preprocess(s.points, self.mount_rotation, coarse)
                    ms += s.geometry.ms
                elif coarse:
                    ms += self.refiner.ensure_coarse(s.geometry)
            except RefineError as exc:
                raise InsufficientPointsError(str(exc)) from None
        return ms

    def propose(self, source: Scan, target: Scan, prior: Optional[np.ndarray] = None,
                split: Optional[Dict[str, float]] = None
                ) -> Tuple[List[Tuple[str, np.ndarray]], Optional[np.ndarray], float]:
        """Seeds in order of preference -> (seeds, network levels or None, network ms).

        ``split`` (a dict) receives the network's projection / encoder / pair milliseconds.
        """
        seeds: List[Tuple[str, np.ndarray]] = []
        levels, ms = None, 0.0
        if "network" in self.seeds:
            ms = self._encode((source, target), split)
            t0 = time.perf_counter()
            levels = self.registrar.register_encoded(source.encoding, target.encoding)
            pair_ms = (time.perf_counter() - t0) * 1e3
            ms += pair_ms
            if split is not None:
                split["pair_ms"] = pair_ms
        if "prior" in self.seeds and prior is not None:
            seeds.append(("prior", np.asarray(prior, dtype=np.float64)))
        if levels is not None:
            # level 0 (last) is the most refined; levels[k] is level 3 - k
            seeds[0:0] = [(f"net{3 - k}", levels[k]) for k in (3, 2, 1, 0)]
        if "identity" in self.seeds:
            seeds.append(("identity", np.eye(4)))
        return seeds, levels, ms

    def register(self, source: Any, target: Any, prior: Optional[np.ndarray] = None
                 ) -> PairEstimate:
        """Estimate T_ts for a pair of Scans (or raw arrays, cleaned here, not cached): what the
        network lane runs on each gap pair.

        Args:
            source: the newer scan; target: the older one.
            prior: optional (4, 4) guess of T_ts (in odometry the tracked chain between the
                two scans: a proposal beside the network's).
        Raises:
            ValueError: a scan is unusable (too few points for the network or GICP).
            FloatingPointError: the network produced a non-finite pose.
        """
        source = self._as_scan(source, "source")
        target = self._as_scan(target, "target")
        split: Dict[str, float] = {}
        seeds, levels, net_ms = self.propose(source, target, prior, split)
        if self.mode == "none":
            return PairEstimate(levels[-1].copy(), True, "", None, levels, "network",
                                network_ms=net_ms, network_split=split)
        pre_ms = self._preprocess((target, source))
        return self._refined(source, target, seeds, levels, net_ms, pre_ms, split)

    def track(self, source: Scan, target: Scan, prior: Optional[np.ndarray] = None
              ) -> PairEstimate:
        """Geometry alone on a pair of scans: GICP coarse to fine from ``prior`` (when given)
        and the identity, verified, without the network -> PairEstimate. The tracking lane's
        registration against one scan: odometry mode "pairs", and a candidate anchor after
        rejected scans. With refine "none" there is no geometry to track with: the network
        registers the pair instead (unverified).

        Raises:
            ValueError: a scan is unusable (too few points for GICP or the network).
        """
        if self.refiner is None:     # refine none: the network registers every scan too
            return self.register(source, target)
        seeds = ([] if prior is None else [("prior", np.asarray(prior, dtype=np.float64))]) \
            + [("identity", np.eye(4))]
        pre_ms = self._preprocess((target, source))
        return self._refined(source, target, seeds, None, 0.0, pre_ms, {})

    def _refined(self, source: Scan, target: Scan, seeds, levels, net_ms: float,
                 pre_ms: float, split: Dict[str, float]) -> PairEstimate:
        res = self.refiner.refine(source.geometry, target.geometry, seeds)
        best = res.best
        weak = None
        if best is not None and best.weakest is not None:     # source frame -> target frame
            weak = np.asarray(best.transform, dtype=np.float64)[:3, :3] @ best.weakest
        return PairEstimate(res.transform, res.accepted, res.reason, res.covariance, levels,
                            best.seed_name if best else "", best.structure_inliers if best
                            else 0.0, net_ms, pre_ms, res.ms, res, network_split=split,
                            kind=res.kind,
                            refused_covariance=(best.covariance if best is not None
                                                and not res.accepted else None),
                            weak_axis=weak)

    def verify(self, source: Scan, target: Scan, T: np.ndarray) -> str:
        """Why T_ts (4, 4) would be rejected as this pair's estimate ("" when it passes): the
        pair verification (``GeometricRefiner.verify_transform``) of a transform that did
        not come from the pair refinement, such as the tracking lane's map alignment."""
        if self.refiner is None:
            return ""
        self._preprocess((target, source), coarse=False)
        return self.refiner.verify_transform(source.geometry, target.geometry, T)

    def check(self, source: Scan, target: Scan, T: np.ndarray,
              covariance: Optional[np.ndarray] = None):
        """:meth:`verify` with the score, and the covariance bound when ``covariance`` (6, 6,
        target frame) is given -> (reason, ``refine.Candidate``): the tracking lane's check
        of each scan against the previous verified one."""
        self._preprocess((target, source), coarse=False)
        return self.refiner.check(source.geometry, target.geometry, T, covariance)


class FunctionPipeline:
    """Adapter: a plain ``register(source_points, target_points)`` function as a pipeline.

    The function returns a (4, 4) T_ts or an object with a ``transform`` attribute (and
    optionally ``accepted``, ``reason``, ``covariance``); ``prepare(points) -> points`` is run
    by :meth:`admit` (it may raise ValueError to refuse a scan). Used by tests and by callers
    that bring their own registration.
    """

    def __init__(self, register: Callable[[np.ndarray, np.ndarray], Any],
                 prepare: Optional[Callable[[np.ndarray], np.ndarray]] = None):
        self.fn = register
        self.prepare = prepare

    def describe(self) -> str:
        return f"custom registration {getattr(self.fn, '__name__', type(self.fn).__name__)}"

    def admit(self, points: Any, stamp_ns: int = 0, frame_id: str = "",
              times: Optional[np.ndarray] = None) -> Scan:
        if self.prepare is not None:
            points = self.prepare(points)
        pts = np.asarray(points)
        if pts.ndim != 2 or pts.shape[1] < 3 or len(pts) == 0:
            raise ValueError(f"expected a non-empty (N, 3|4) array, got shape {pts.shape}")
        return Scan(pts, int(stamp_ns), str(frame_id))

    def register(self, source: Scan, target: Scan, prior: Optional[np.ndarray] = None
                 ) -> PairEstimate:
        t0 = time.perf_counter()
        out = self.fn(source.points, target.points)
        ms = (time.perf_counter() - t0) * 1e3
        T = getattr(out, "transform", out)
        return PairEstimate(T, bool(getattr(out, "accepted", True)),
                            str(getattr(out, "reason", "")), getattr(out, "covariance", None),
                            getattr(out, "levels", None), network_ms=ms,
                            extra=out if hasattr(out, "transform") else None)

    #: the tracking lane registers with the same function (scan against the previous one)
    track = register
