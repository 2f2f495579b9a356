"""Scan-to-scan odometry on top of any pair registration: the ROS-free core of the node.

Nothing here imports rclpy: the node (``regformer_ros.ros.node``) is glue around these pieces,
and they are unit-tested on their own with an injected ``register`` function.

Pairing (``PairBuffer``)
    Accepted scans are numbered 0, 1, 2, ... (rejected and dropped scans get no number).
    Scan i is registered against the scan ``gap`` accepted scans before it (i - gap). The first
    scans, which have no scan ``gap`` before them, are paired with the *oldest* scan still held,
    i.e. scan 0: with gap = 3, scans 1, 2 and 3 all pair with scan 0, scan 4 with 1, 5 with 2.
    Scan 0 has no pair: its pose is the identity (the odom frame is the base frame at scan 0).

Poses
    ``register(source, target)`` returns T_ts, mapping points of the SOURCE scan (the newer
    one, i) into the TARGET scan's frame (the older one, j = pair of i), both in the LiDAR
    frame. The accumulated LiDAR pose is ``P_i = P_j @ T_ts``. With the LiDAR -> base extrinsic
    E (maps LiDAR points into the base frame, ``p_base = E p_lidar``), base poses and base
    relative motions are the conjugates ``E P E^-1`` and ``E T E^-1``.

Twist
    ``twist_from_relative(T_rel, dt)``: the constant body twist that moves the child frame by
    T_rel (base frame, scan j -> scan i) in dt seconds, i.e. ``log(T_rel) / dt``: linear
    (m/s) and angular (rad/s) velocity expressed in the child (base) frame, as
    nav_msgs/Odometry wants it.

Time and frames
    A scan whose stamp is not strictly after the last accepted scan's stamp (duplicate or
    backwards) is rejected, as is a scan whose frame id differs from the first accepted scan's
    (``reset()`` forgets both). Rejections raise :class:`ScanRejected` with a one-line reason
    and a ``kind`` ("stamp", "frame", "points", "registration"); the state is left unchanged.

Where the rest lives: SE(3), twists and pose covariances in ``geometry``; deskewing in
``deskew``; the node's latest-wins slot and statistics in ``slot`` and ``stats``.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from typing import Any, Callable, Deque, Dict, Optional, Sequence, Tuple

import numpy as np

from .deskew import motion_compensate, sweep_mid
from .heading import HeadingConfig, HeadingEstimator, parse_heading
from .local_map import MAP_RESTART_REFUSALS, StreamMap
from ..geometry import (check_transform, compose_covariance, conjugate_covariance,
                       floor_covariance, invert_transform, orthonormalize, pose_difference,
                       se3_exp, se3_log, twist_from_relative)
from ..registration.pipeline import NETWORK_MODES, FunctionPipeline, Scan

__all__ = [
    "ScanRejected",
    "Frame",
    "OdometryStep",
    "PairBuffer",
    "Odometry",
    "stamp_problem",
    "frame_problem",
]

#: Kinds of rejection reported by ScanRejected.kind (and counted by Stats).
REJECT_KINDS = ("stamp", "frame", "points", "registration", "verification",
                "tf")      # tf: the node waits for the LiDAR mount in TF (extrinsic_from_tf)


class ScanRejected(ValueError):
    """A scan was not used. ``kind`` is one of REJECT_KINDS; ``str(exc)`` is the reason."""

    def __init__(self, kind: str, reason: str):
        super().__init__(reason)
        self.kind = kind
        self.reason = reason


# --------------------------------------------------------------------------------------------
# small pure helpers
# --------------------------------------------------------------------------------------------

def stamp_problem(previous_ns: Optional[int], stamp_ns: int) -> Optional[str]:
    """Why ``stamp_ns`` cannot follow ``previous_ns`` (None when it can; None previous = any)."""
    if previous_ns is None:
        return None
    if stamp_ns == previous_ns:
        return f"duplicate stamp {_fmt_ns(stamp_ns)} (same as the previous scan)"
    if stamp_ns < previous_ns:
        return (f"stamp {_fmt_ns(stamp_ns)} goes backwards by "
                f"{(previous_ns - stamp_ns) / 1e6:.3f} ms (previous {_fmt_ns(previous_ns)})")
    return None


def frame_problem(expected: Optional[str], frame_id: str) -> Optional[str]:
    """Why a scan in ``frame_id`` cannot follow scans in ``expected`` (None when it can)."""
    if expected is None or frame_id == expected:
        return None
    return (f"frame id changed from {expected!r} to {frame_id!r} "
            "(call the reset service to start over in the new frame)")


def _fmt_ns(ns: int) -> str:
    sec, nsec = divmod(int(ns), 1_000_000_000)
    return f"{sec}.{nsec:09d}"



# --------------------------------------------------------------------------------------------
# pairing and accumulation
# --------------------------------------------------------------------------------------------

@dataclass
class Frame:
    """One scan as the pairing buffer holds it.

    Attributes:
        index: frame number (0 after a reset).
        scan: the admitted scan (``pipeline.Scan``: points plus cached encoding/geometry).
        pose_lidar: (4, 4) float64 LiDAR pose of this scan in the odom frame.
        pose_cov: (6, 6) covariance of pose_lidar (odom frame, ROS order).
    """

    index: int
    scan: Scan
    pose_lidar: np.ndarray
    pose_cov: np.ndarray

    @property
    def stamp_ns(self) -> int:
        return self.scan.stamp_ns

    @property
    def frame_id(self) -> str:
        return self.scan.frame_id

    @property
    def points(self) -> np.ndarray:
        return self.scan.points


class PairBuffer:
    """Holds the last ``gap`` accepted frames; the oldest one is the next scan's target.

    With frames 0 .. i-1 pushed, the buffer holds frames max(0, i - gap) .. i-1, so
    :meth:`target` is frame i - gap once i >= gap, and frame 0 before that (see the module
    docstring). Memory is bounded by ``gap`` scans.
    """

    def __init__(self, gap: int = 1):
        if isinstance(gap, bool) or not isinstance(gap, (int, np.integer)) or gap < 1:
            raise ValueError(f"gap must be an integer >= 1, got {gap!r}")
        self.gap = int(gap)
        self._frames: Deque[Frame] = deque(maxlen=self.gap)

    def target(self) -> Optional[Frame]:
        """The frame the next accepted scan pairs with (None while empty)."""
        return self._frames[0] if self._frames else None

    def newest(self) -> Optional[Frame]:
        return self._frames[-1] if self._frames else None

    def push(self, frame: Frame) -> None:
        self._frames.append(frame)  # maxlen evicts the oldest

    def clear(self) -> None:
        self._frames.clear()

    def __len__(self) -> int:
        return len(self._frames)

    def frames(self) -> Tuple[Frame, ...]:
        """The held frames, oldest first."""
        return tuple(self._frames)


@dataclass
class OdometryStep:
    """What one scan produced (construct with keywords).

    Attributes:
        index: frame number of the scan (0 = the first after start/reset).
        stamp_ns: the scan's stamp (every output of this scan carries it).
        frame_id: the scan's LiDAR frame id.
        accepted: False when the pair failed verification: then ``relative`` is None, the pose
            is the constant-velocity prediction and ``pose_cov`` is inflated; publish no
            relative pose for it.
        reason: why it was rejected ("" when accepted).
        target_index, target_stamp_ns: the scan it was paired with (None for scan 0).
        relative_lidar: (4, 4) T_ts in the LiDAR frame (None for scan 0 and rejected scans).
        relative: (4, 4) the same motion in the base frame, ``E T_ts E^-1``:
            ``pose = pose_of(target_index) @ relative``.
        relative_cov: (6, 6) covariance of ``relative`` (ROS order, in the target base frame).
        pose_lidar: (4, 4) accumulated LiDAR pose in the odom frame.
        pose: (4, 4) accumulated base pose in the odom frame.
        pose_cov: (6, 6) covariance of ``pose`` (odom frame, ROS order).
        twist: (6,) linear (m/s) and angular (rad/s) velocity in the base frame.
        dt_s: stamp difference to the target in seconds (None for scan 0).
        registration_ms: time the pipeline took for this scan (0 for scan 0), local-map
            refinement included.
        deskew_ms, map_ms: time spent on motion compensation and on the local map (refinement
            against it and inserting the scan).
        reanchored: True when this scan re-anchored tracking after rejected scans.
        outage_s: seconds since the last verified scan (0 when this one is verified): how long
            the published pose has been a prediction.
        twist_cov: (6, 6) covariance of ``twist`` during an outage (None when verified: the
            node derives it from the relative covariance).
        estimate: the pipeline's ``PairEstimate`` (None for scan 0).
        info: a custom registration function's own result (``FunctionPipeline``), else the
            estimate.
        heading_note: a log line when this scan decided the driving direction
            (``heading="auto"``), else "".
    """

    index: int
    stamp_ns: int
    frame_id: str
    pose_lidar: np.ndarray
    pose: np.ndarray
    pose_cov: np.ndarray
    twist: np.ndarray
    accepted: bool = True
    reason: str = ""
    target_index: Optional[int] = None
    target_stamp_ns: Optional[int] = None
    relative_lidar: Optional[np.ndarray] = None
    relative: Optional[np.ndarray] = None
    relative_cov: Optional[np.ndarray] = None
    dt_s: Optional[float] = None
    registration_ms: float = 0.0
    deskew_ms: float = 0.0
    map_ms: float = 0.0
    reanchored: bool = False
    outage_s: float = 0.0
    twist_cov: Optional[np.ndarray] = None
    estimate: Any = None
    info: Any = None
    heading_note: str = ""

    def stage_ms(self) -> Dict[str, float]:
        """Milliseconds of this scan per stage of ``Odometry.process``: deskew, projection,
        encoder, BAT + heads, GICP preprocessing, refine + verify, local map (0 where a stage
        did not run; what ``regformer bench`` and the node's diagnostics report)."""
        est = self.estimate
        split = getattr(est, "network_split", None) or {}
        return {"deskew_ms": self.deskew_ms,
                "projection_ms": split.get("projection_ms", 0.0),
                "encoder_ms": split.get("encoder_ms", 0.0),
                "bat_heads_ms": split.get("pair_ms", 0.0),
                "refine_preprocess_ms": getattr(est, "preprocess_ms", 0.0),
                "refine_ms": getattr(est, "refine_ms", 0.0), "map_ms": self.map_ms}


RegisterFn = Callable[[np.ndarray, np.ndarray], Any]


@dataclass
class _Pair:
    """One registration of the stream's new scan (``Odometry._register``).

    Attributes:
        target: the frame it was registered against.
        estimate: the pipeline's estimate (``accepted``, ``transform``, ``covariance``, ...).
        ms: wall time of the registration(s), in milliseconds.
        reanchored: the target is the candidate anchor, and tracking restarted from it.
    """

    target: "Frame"
    estimate: Any
    ms: float
    reanchored: bool = False


@dataclass
class _Motion:
    """The motion a verified pair publishes (``Odometry._map_step``).

    Attributes:
        transform: (4, 4) T_ts, map-refined where the map's correction verified.
        map_shift: (6,) the map-refined motion minus the pair estimate, per axis (None when
            the map did not refine it, or ``map_disagreement`` is off).
        map_ms, deskew_ms: time of the map refinement and of the second deskew pass.
    """

    transform: np.ndarray
    map_shift: Optional[np.ndarray] = None
    map_ms: float = 0.0
    deskew_ms: float = 0.0

#: Default relative-pose covariance diagonal when the registration gives none (refine none).
DEFAULT_RELATIVE_FALLBACK = (0.0025, 0.0025, 0.0025, 2.5e-5, 2.5e-5, 2.5e-5)
#: Default floor of every relative-pose covariance diagonal (GICP's can be optimistic).
DEFAULT_RELATIVE_FLOOR = (1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6)


class Odometry:
    """Pairs scans at a gap, registers each pair with a pipeline, accumulates poses.

    Args:
        pipeline: a ``pipeline.RegistrationPipeline`` (``admit`` + ``register``), or a plain
            ``register(source, target)`` function returning a (4, 4) T_ts or an object with a
            ``transform`` attribute (wrapped in ``pipeline.FunctionPipeline``). Source is the
            newer scan, target the older one. A ValueError, ArithmeticError or RuntimeError
            from it rejects the scan (kind "registration"; an ``InsufficientPointsError`` is a
            ValueError).
        gap: pair distance in accepted scans (>= 1; see the module docstring).
        extrinsic: (4, 4) LiDAR -> base transform E (identity by default). With a
            ``RegistrationPipeline`` its rotation R is applied to the scans first
            (``set_mount``: a tilted or inverted LiDAR registers as a level one); poses and
            ``pose_lidar`` are then those of the level frame R (LiDAR), and ``extrinsic`` is the
            translation alone. A plain register function works in the LiDAR frame as given.
        level: False registers in the LiDAR frame as given also with a pipeline (the
            behaviour before mounts were levelled; benchmarks/tilted_mount.py compares).
        prepare: with a plain function only: ``prepare(points) -> points`` run on every scan
            first (ValueError rejects the scan with kind "points").
        relative_fallback: (6,) covariance diagonal of a pair whose estimate has none.
        relative_floor: (6,) floor of every pair covariance diagonal.
        reject_inflation: a rejected scan's pose covariance is at least this factor (>= 100)
            times the last accepted scan's pose covariance (plus as much of the last pair's
            covariance), and at least ``reject_covariance`` (6,) on the diagonal.
        reject_covariance: (6,) diagonal floor of a rejected scan's pose covariance.
        max_prior_gap_s: no constant-velocity prior for a scan more than this many seconds
            after the last accepted one (the motion since is unknown).
        unknown_speed: (m/s, rad/s) the motion a rejected scan's covariance allows for while
            no velocity is known (before two scans have verified, and after re-anchoring):
            see "Outages" below. 20 m/s covers a road vehicle at 72 km/h; a slower robot
            can give its own top speed.
        outage_accel: (m/s^2, rad/s^2) the unknown acceleration an outage's covariance allows
            for (see "Outages" below).
        deskew: motion-compensate scans that carry per-point times (``Scan.times``) with
            the constant-velocity twist of the last two accepted scans before they are
            registered (as KISS-ICP does), to mid-sweep (see ``_deskew``). Scans without
            times are untouched.
        map_disagreement: True (default): with the local map, the published motion is the
            map-refined one, not the pair's, so its covariance is the pair's plus the
            squared difference of the two per axis (``diag(d d^T)``, d = the map-refined
            motion minus the pair estimate). The pair's Hessian describes the pair estimate
            only; how far the map moved it is the one measured sign of that estimate's error.
            Without it the published relative poses of the real HDL-32E drive were
            optimistic (NEES 2.0-6.9 per axis, ``benchmarks/covariance_calibration.py``).
            False: the pair's covariance alone (the behaviour before 2026-12-20).
        deskew_passes: 2 (default) deskews each scan a second time from its raw points with
            the verified pair's own motion before the local-map refinement (``_redeskew``);
            1 keeps the first pass only.
        network: "always" (default) runs the network on every pair; "on_demand" lets the
            constant-velocity prior alone register a pair when it verifies clearly, and runs
            the network where it does not, where there is no prior (start, a stamp gap
            beyond ``max_prior_gap_s``, re-anchoring), after a drop (the pair spans more
            than 1.5 times the previous pair's time), after a rejected pair, and at least
            every ``network_every``-th pair (see ``pipeline.NETWORK_MODES``).
        network_every: see ``network`` (>= 1; 1 = on every pair, as "always").
        heading: the driving direction in the (level) LiDAR frame, which the network's input
            is turned by (``Registrar.set_heading``; ``odometry.heading``): "auto" (default)
            measures it from the first ``heading_config.min_travel_m`` of verified motion,
            with a GICP pipeline only (refine "none" verifies nothing, so nothing is
            measured); a number (degrees) sets it; "off" turns nothing. The decision is kept
            across :meth:`reset` (it belongs to the mount).
        heading_config: when "auto" decides (``heading.HeadingConfig``).

    Local map (``map``, a ``local_map.StreamMap``): when the pipeline's odometry mode is
    "local_map" (``RegistrationPipeline(odometry="local_map")``, the default), each verified
    pair estimate is refined against a local map of recent accepted scans (the published
    relative pose is then ``pose_target^-1 @ pose_new``, so poses still compose) and the scan
    is inserted at its pose; re-anchoring and reset restart the map. The map's correction is
    verified like a pair; a scan whose correction is refused keeps its pair estimate and
    stays out of the map, and after ``MAP_RESTART_REFUSALS`` refusals in a row the map
    restarts from the newest scan.

    Verification rejects and re-anchoring: a pair the pipeline does not accept yields a step
    with ``accepted=False`` (pose = constant-velocity prediction, inflated covariance, no
    relative pose) and the scan is kept as a *candidate anchor*. The next scan is registered
    against its normal target first; if that is rejected too, it is registered against the
    candidate anchor, and if that pair is accepted, tracking re-anchors there: the buffer
    restarts from the anchor (pose = its prediction), so odometry resumes after a jump (a
    kidnapped sensor, a bag that skips to another place) instead of failing forever, while a
    single bad scan between good ones is simply skipped.

    Outages (rejected scans): the published pose is the constant-velocity extrapolation from
    the last verified scan for up to ``max_prior_gap_s``, then held there: it never moves back
    (the last verified pose lies behind it). Its covariance grows with the time t since the
    last verified scan: on top of the inflated floor above, each translation variance gains
    (a t^2 / 2)^2 + (|v| max(0, t - max_prior_gap_s))^2 (a = outage_accel[0], v the last
    velocity: the motion the held pose no longer follows), each rotation variance the same
    with the angular terms. The twist is the last velocity while extrapolating, zero once
    the pose is held, with a covariance that covers the difference ((a t)^2 + v^2). While no
    velocity is known (the first scans, or just after re-anchoring) the pose stays where the
    last verified scan was, and the variances gain (u t)^2 with u = ``unknown_speed`` (the
    twist's u^2): on an open simulated town whose first pairs did not verify, the held pose
    was 4.6 m behind at a published sigma of 1.0 m before this term. A rejected scan never
    enters the local map.

    Not thread-safe: the node serialises :meth:`process` and :meth:`reset` with a lock.
    """

    def __init__(self, pipeline: Any, gap: int = 1, extrinsic: Optional[np.ndarray] = None,
                 prepare: Optional[Callable[[np.ndarray], np.ndarray]] = None,
                 relative_fallback: Sequence[float] = DEFAULT_RELATIVE_FALLBACK,
                 relative_floor: Sequence[float] = DEFAULT_RELATIVE_FLOOR,
                 reject_inflation: float = 100.0,
                 reject_covariance: Sequence[float] = (1.0, 1.0, 1.0, 0.1, 0.1, 0.1),
                 max_prior_gap_s: float = 1.0, outage_accel: Sequence[float] = (3.0, 1.0),
                 unknown_speed: Sequence[float] = (20.0, 1.0),
                 deskew: bool = True,
                 deskew_passes: int = 2, network: str = "always", network_every: int = 10,
                 level: bool = True, map_disagreement: bool = True,
                 heading: Any = "auto", heading_config: HeadingConfig = HeadingConfig()):
        if hasattr(pipeline, "admit") and hasattr(pipeline, "register"):
            if prepare is not None:
                raise ValueError("prepare is for plain register functions; a pipeline admits "
                                 "its own scans")
            self.pipeline = pipeline
        elif callable(pipeline):
            self.pipeline = FunctionPipeline(pipeline, prepare)
        else:
            raise TypeError(f"expected a pipeline or a register function, got "
                            f"{type(pipeline).__name__}")
        self.buffer = PairBuffer(gap)
        self._level = bool(level)
        self.set_extrinsic(np.eye(4) if extrinsic is None else extrinsic)
        self.relative_fallback = np.diag(self._diag6("relative_fallback", relative_fallback))
        self.relative_floor = self._diag6("relative_floor", relative_floor)
        if not reject_inflation >= 100:
            raise ValueError(f"reject_inflation must be >= 100, got {reject_inflation}")
        self.reject_inflation = float(reject_inflation)
        self.reject_covariance = self._diag6("reject_covariance", reject_covariance)
        if not (math.isfinite(max_prior_gap_s) and max_prior_gap_s >= 0):
            raise ValueError(f"max_prior_gap_s must be >= 0, got {max_prior_gap_s}")
        self.max_prior_gap_ns = int(max_prior_gap_s * 1e9)
        acc = np.asarray(outage_accel, dtype=np.float64).reshape(-1)
        if acc.shape != (2,) or not np.isfinite(acc).all() or (acc < 0).any():
            raise ValueError(f"outage_accel needs 2 finite non-negative values (m/s^2, "
                             f"rad/s^2), got {list(acc)}")
        self.outage_accel = acc
        u = np.asarray(unknown_speed, dtype=np.float64).reshape(-1)
        if u.shape != (2,) or not np.isfinite(u).all() or (u < 0).any():
            raise ValueError(f"unknown_speed needs 2 finite non-negative values (m/s, rad/s), "
                             f"got {list(u)}")
        self.unknown_speed = u
        self.deskew = bool(deskew)
        if int(deskew_passes) not in (1, 2):
            raise ValueError(f"deskew_passes must be 1 or 2, got {deskew_passes}")
        self.deskew_passes = int(deskew_passes)
        if network not in NETWORK_MODES:
            raise ValueError(f"network must be one of {', '.join(NETWORK_MODES)}, got "
                             f"{network!r}")
        if isinstance(network_every, bool) or int(network_every) != network_every \
                or network_every < 1:
            raise ValueError(f"network_every must be an integer >= 1, got {network_every!r}")
        self.network = network
        self.network_every = int(network_every)
        self.map_disagreement = bool(map_disagreement)
        #: the local map of this stream (the one place it changes; no-op without one)
        self.map = StreamMap(self.pipeline)
        self._set_heading_mode(parse_heading(heading), heading_config)
        self.reset()

    def _set_heading_mode(self, mode: Any, config: HeadingConfig) -> None:
        registrar = getattr(self.pipeline, "registrar", None)
        self._registrar = registrar if hasattr(registrar, "set_heading") else None
        #: measures the driving direction while heading is "auto" and unknown, else None
        self.heading = None
        if self._registrar is None:
            return
        if mode == "auto":
            if getattr(self.pipeline, "mode", "none") == "gicp":
                self.heading = HeadingEstimator(config)
        else:
            self._registrar.set_heading(0.0 if mode == "off" else mode)

    def _observe_heading(self, T: np.ndarray, step: OdometryStep) -> None:
        """A verified motion for the heading estimator; sets the network's heading once."""
        if self.heading is None or self.heading.heading_deg is not None:
            return
        h = self.heading.add(T, self.gap)
        if h is None:
            return
        self._registrar.set_heading(h)
        step.heading_note = self.heading.describe()

    def set_extrinsic(self, extrinsic: np.ndarray) -> None:
        """Set the LiDAR -> base extrinsic (4, 4): at construction, or before the first scan
        (the node, once TF has the mount). Raises ValueError for a bad transform or once
        scans have been taken (their poses are in the old frame)."""
        if getattr(self, "n_frames", 0):
            raise ValueError("the extrinsic can only change before the first scan")
        E = np.asarray(extrinsic, dtype=np.float64)
        problem = check_transform(E, tol=1e-6)
        if problem:
            raise ValueError("extrinsic: " + problem.replace("registration returned ", ""))
        #: the LiDAR -> base extrinsic as given
        self.mount = E
        if hasattr(self.pipeline, "set_mount") and not self._level:
            self.pipeline.set_mount(None)
        elif hasattr(self.pipeline, "set_mount"):
            # register level: the pipeline rotates each scan by the mount rotation on admit,
            # and poses are those of the level frame, conjugated by the translation alone
            # (E P_lidar E^-1 = E_t (R P_lidar R^-1) E_t^-1, E = E_t R)
            self.pipeline.set_mount(E[:3, :3])
            if self.pipeline.mount_rotation is not None:
                E = np.eye(4)
                E[:3, 3] = self.mount[:3, 3]
        self.extrinsic = E
        self._extrinsic_inv = invert_transform(E)

    def set_relative_covariances(self, fallback: Sequence[float], floor: Sequence[float]
                                 ) -> None:
        """Replace ``relative_fallback`` and ``relative_floor`` (6,) from the next pair on."""
        self.relative_fallback = np.diag(self._diag6("relative_fallback", fallback))
        self.relative_floor = self._diag6("relative_floor", floor)

    @staticmethod
    def _diag6(name: str, v: Sequence[float]) -> np.ndarray:
        d = np.asarray(v, dtype=np.float64).reshape(-1)
        if d.shape != (6,) or not np.isfinite(d).all() or (d < 0).any():
            raise ValueError(f"{name} needs 6 finite non-negative values, got {list(d)}")
        return d

    @property
    def gap(self) -> int:
        return self.buffer.gap

    def reset(self) -> None:
        """Forget every scan: the next accepted scan is scan 0 again, at the identity pose."""
        self.buffer.clear()
        self.n_frames = 0
        self.last_stamp_ns: Optional[int] = None
        self.frame_id: Optional[str] = None
        self.pose_lidar = np.eye(4)
        self.pose_cov = np.zeros((6, 6))
        self.last_step: Optional[OdometryStep] = None
        self._history: Deque[Frame] = deque(maxlen=2)   # last two accepted frames (velocity)
        self.last_verified_ns: Optional[int] = None     # stamp of the newest accepted scan
        self._last_twist = np.zeros(6)                  # its twist (base frame)
        self._anchor: Optional[Frame] = None            # newest rejected scan
        # the last verified pair's published covariance: a rejected scan inflates it
        self._last_pair_cov = np.diag(self.relative_floor)
        self.n_rejected = 0
        self.n_reanchored = 0
        self.n_network = 0            # pairs on which the network ran
        self._pairs_since_network = 0
        self.map.clear()

    @property
    def pose(self) -> np.ndarray:
        """(4, 4) current base pose in the odom frame."""
        return self.extrinsic @ self.pose_lidar @ self._extrinsic_inv

    def check(self, stamp_ns: int, frame_id: str) -> None:
        """Raise ScanRejected if a scan with this stamp / frame id cannot be accepted now."""
        problem = stamp_problem(self.last_stamp_ns, int(stamp_ns))
        if problem:
            raise ScanRejected("stamp", problem)
        problem = frame_problem(self.frame_id, str(frame_id))
        if problem:
            raise ScanRejected("frame", problem)

    def predict(self, stamp_ns: int) -> Optional[np.ndarray]:
        """Constant-velocity LiDAR pose at ``stamp_ns`` from the last two accepted scans."""
        xi = self.velocity(stamp_ns)
        if xi is None:
            return None
        b = self._history[-1]
        return b.pose_lidar @ se3_exp(xi * ((stamp_ns - b.stamp_ns) * 1e-9))

    def velocity(self, stamp_ns: int) -> Optional[np.ndarray]:
        """(6,) body twist (v, w) of the last two accepted scans, or None (unknown / stale)."""
        if len(self._history) < 2:
            return None
        a, b = self._history
        dt = (b.stamp_ns - a.stamp_ns) * 1e-9
        if dt <= 0 or stamp_ns - b.stamp_ns > self.max_prior_gap_ns:
            return None
        return se3_log(invert_transform(a.pose_lidar) @ b.pose_lidar) / dt

    # ------------------------------------------------------------------ the stream loop
    def process(self, points: Any, stamp_ns: int, frame_id: str = "") -> OdometryStep:
        """Take one scan (N, 3|4) or a ``pipeline.Scan``.

        Returns the step (``accepted`` False when the pair failed verification), or raises
        ScanRejected when the scan cannot be used at all (then nothing changes).

        One named step each. The pair buffer and the velocity history change only in
        ``_track``, the local map only through ``self.map``, the held pose and stamp only in
        ``_record``; the candidate anchor and the outage's start in ``_commit`` / ``_reject``.
        """
        scan = self._admit(points, int(stamp_ns), str(frame_id))     # clean, or ScanRejected
        deskew_ms = self._deskew(scan)                                # to mid-sweep
        target = self.buffer.target()                                 # the scan `gap` before
        if target is None:
            return self._first(scan, deskew_ms)
        pair = self._register_pair(scan, target)                      # verified, or not
        if not pair.estimate.accepted:
            return self._reject(scan, pair, deskew_ms)                # predicted, inflated
        motion = self._map_step(scan, pair)                           # refined by the map
        return self._accept(scan, pair, motion, deskew_ms)            # published

    def _admit(self, points: Any, stamp_ns: int, frame_id: str) -> Scan:
        self.check(stamp_ns, frame_id)
        if isinstance(points, Scan):
            points.stamp_ns, points.frame_id = stamp_ns, frame_id
            return points
        try:
            return self.pipeline.admit(points, stamp_ns, frame_id)
        except ValueError as exc:
            raise ScanRejected("points", str(exc)) from None

    def _deskew(self, scan: Scan) -> float:
        """Deskew a new scan to mid-sweep (and, the first time a velocity is known, the
        held scans, so that a pair never mixes a raw scan with a deskewed one) -> ms spent.

        Mid-sweep, not the stamp: deskewing to the stamp shifts the whole scan rigidly by
        t_mid * (velocity error); the pair estimate absorbs that shift, the next velocity
        inherits half of it with the opposite sign, and the loop oscillates (a root at -1:
        measured unstable). At mid-sweep the correction has no rigid part; the pose at the
        stamp is recovered afterwards with ``Scan.to_stamp``, outside the loop."""
        t0 = time.perf_counter()
        xi = (self.velocity(scan.stamp_ns)
              if self.deskew and scan.times is not None and not scan.deskewed else None)
        if xi is not None:
            _compensate(scan, xi)
            moved = False
            for f in self._held_frames():
                if _compensate(f.scan, xi):
                    # computed from the raw points; its registration frame moves to mid-sweep
                    f.scan.encoding = f.scan.geometry = None
                    f.pose_lidar = f.pose_lidar @ invert_transform(f.scan.to_stamp)
                    moved = True
            if moved:
                self.map.rebuild([(f.scan, f.pose_lidar) for f in self.buffer.frames()])
        return (time.perf_counter() - t0) * 1e3

    def _held_frames(self) -> Tuple[Frame, ...]:
        """The pair buffer's frames, then the velocity history's not among them (the same
        ``Frame`` objects can be in both)."""
        held = list(self.buffer.frames())
        held += [f for f in self._history if not any(f is g for g in held)]
        return tuple(held)

    def _redeskew(self, scan: Scan, T: np.ndarray, dt_s: float) -> bool:
        """Second deskew pass: the scan deskewed again from its raw points with the twist of
        the pair just estimated (``T``: target -> scan over ``dt_s``), its GICP preprocessing
        redone, for the local-map refinement that follows -> whether it ran.

        The first pass used the velocity of the two scans before, which lags the sweep by
        one or more frame periods; the current pair's motion is the sweep's own for
        end-stamped sweeps (Velodyne) and one period closer for start-stamped ones (Ouster).
        The network encoding is kept (the proposal is made; the correction is millimetres).
        Only with a local map (the pair estimate itself is not redone) and ``deskew_passes``
        2."""
        if (self.deskew_passes < 2 or not scan.deskewed or scan.raw_points is None
                or not 0 < dt_s * 1e9 <= self.max_prior_gap_ns   # a stale pair's average
                or not self.map.enabled):
            return False
        xi = se3_log(T) / dt_s
        t_mid = sweep_mid(scan.times)
        scan.points = motion_compensate(scan.raw_points, scan.times - t_mid, xi)
        scan.to_stamp = se3_exp(-t_mid * xi)
        scan.geometry = None
        try:
            self.pipeline.preprocess(scan)
        except ValueError:
            return False    # the map refinement is skipped (it needs the geometry)
        return True

    @staticmethod
    def _at_stamp(pose: np.ndarray, scan: Scan) -> np.ndarray:
        """A scan's registration-frame pose -> the pose of the sensor at its stamp."""
        return pose if scan.to_stamp is None else pose @ scan.to_stamp

    def _network_needed(self, scan: Scan, predicted: Optional[np.ndarray]) -> bool:
        """Whether this pair must run the network (always, unless ``network="on_demand"``
        finds a fresh prior on a regular stream; see the class docstring)."""
        if self.network == "always" or predicted is None or len(self._history) < 2:
            return True
        if self.last_step is None or not self.last_step.accepted:
            return True                   # after a rejected pair (or re-anchoring)
        if self._pairs_since_network + 1 >= self.network_every:
            return True
        a, b = self._history
        return scan.stamp_ns - b.stamp_ns > 1.5 * (b.stamp_ns - a.stamp_ns)   # a drop / gap

    def _register(self, scan: Scan, target: Frame, predicted: Optional[np.ndarray]) -> _Pair:
        prior = None if predicted is None else invert_transform(target.pose_lidar) @ predicted
        kw = {} if self._network_needed(scan, predicted) else {"network": False}
        t0 = time.perf_counter()
        try:
            est = self.pipeline.register(scan, target.scan, prior, **kw)
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            raise ScanRejected("registration", f"registration failed: "
                                               f"{type(exc).__name__}: {exc}") from None
        ms = (time.perf_counter() - t0) * 1e3
        if getattr(est, "levels", None) is not None:
            self.n_network += 1
            self._pairs_since_network = 0
        else:
            self._pairs_since_network += 1
        problem = check_transform(est.transform)
        if problem:
            raise ScanRejected("registration", problem)
        return _Pair(target, est, ms)

    def _register_pair(self, scan: Scan, target: Frame) -> _Pair:
        """The scan against its target with the constant-velocity prior; when that fails
        verification and a rejected scan is waiting as the candidate anchor, against the
        anchor too: if that verifies, tracking re-anchors there (see the class docstring)."""
        pair = self._register(scan, target, self.predict(scan.stamp_ns))
        if pair.estimate.accepted or self._anchor is None:
            return pair
        anchor = self._anchor
        try:
            again = self._register(scan, anchor, None)
        except ScanRejected:
            again = None
        ms = pair.ms + (again.ms if again is not None else 0.0)
        if again is None or not again.estimate.accepted:
            return _Pair(target, pair.estimate, ms)
        # re-anchor: pairing restarts from the rejected scan at its predicted pose
        self._track(anchor, restart=True)
        self.map.restart([(anchor.scan, anchor.pose_lidar)])
        self.n_reanchored += 1
        return _Pair(anchor, again.estimate, ms, reanchored=True)

    def _map_step(self, scan: Scan, pair: _Pair) -> _Motion:
        """The verified pair estimate refined against the local map (after the second deskew
        pass), where there is one."""
        T = np.array(pair.estimate.transform, dtype=np.float64)
        if not self.map.enabled:
            return _Motion(T)
        t0 = time.perf_counter()
        deskew_ms = 0.0
        if self._redeskew(scan, T, (scan.stamp_ns - pair.target.stamp_ns) * 1e-9):
            deskew_ms = (time.perf_counter() - t0) * 1e3
            t0 = time.perf_counter()
        c = self.map.correct(scan, pair.target, T)
        shift = (pose_difference(c.transform, c.pair)
                 if c.refined and self.map_disagreement else None)
        return _Motion(c.transform, shift, (time.perf_counter() - t0) * 1e3, deskew_ms)

    # --------------------------------------------------------------- publish decisions
    def _first(self, scan: Scan, deskew_ms: float) -> OdometryStep:
        """Scan 0 (or the first after a reset): the odom frame's origin."""
        E, E_inv = self.extrinsic, self._extrinsic_inv
        pose_lidar, pose_cov = np.eye(4), np.zeros((6, 6))
        step = OdometryStep(index=self.n_frames, stamp_ns=scan.stamp_ns,
                            frame_id=scan.frame_id, pose_lidar=pose_lidar,
                            pose=E @ pose_lidar @ E_inv, pose_cov=pose_cov,
                            twist=np.zeros(6))
        step.map_ms = self._commit(Frame(self.n_frames, scan, pose_lidar, pose_cov), step)
        return self._record(step, pose_lidar, pose_cov, deskew_ms)

    def _accept(self, scan: Scan, pair: _Pair, motion: _Motion,
                deskew_ms: float) -> OdometryStep:
        """A verified pair: the motion composed onto the target's pose, published at the
        stamps."""
        E, E_inv = self.extrinsic, self._extrinsic_inv
        target, est, T = pair.target, pair.estimate, motion.transform
        cov_T = (self.relative_fallback if est.covariance is None
                 else floor_covariance(est.covariance, self.relative_floor))
        if motion.map_shift is not None:   # the published motion is the map's (see __init__)
            cov_T = cov_T + np.diag(motion.map_shift ** 2)
        self._last_pair_cov = cov_T
        pose_lidar = orthonormalize(target.pose_lidar @ T)
        pose_cov = compose_covariance(target.pose_lidar, target.pose_cov, T, cov_T)
        # what is published: poses of the sensor at the stamps (deskewed scans are
        # registered at mid-sweep)
        pub = self._at_stamp(pose_lidar, scan)
        T_pub = invert_transform(self._at_stamp(target.pose_lidar, target.scan)) @ pub
        relative = E @ T_pub @ E_inv
        dt = (scan.stamp_ns - target.stamp_ns) * 1e-9
        step = OdometryStep(
            index=self.n_frames, stamp_ns=scan.stamp_ns, frame_id=scan.frame_id,
            pose_lidar=pub, pose=E @ pub @ E_inv,
            pose_cov=conjugate_covariance(pub, pose_cov, E),
            twist=twist_from_relative(relative, dt), accepted=True,
            target_index=target.index, target_stamp_ns=target.stamp_ns,
            relative_lidar=T_pub, relative=relative,
            relative_cov=conjugate_covariance(T, cov_T, E), dt_s=dt,
            registration_ms=float(pair.ms + motion.map_ms), reanchored=pair.reanchored,
            estimate=est, info=est.extra if getattr(est, "extra", None) is not None else est)
        insert_ms = self._commit(Frame(self.n_frames, scan, pose_lidar, pose_cov), step)
        step.map_ms = motion.map_ms + insert_ms
        self._observe_heading(T, step)
        return self._record(step, pose_lidar, pose_cov, deskew_ms + motion.deskew_ms)

    def outage_s(self, stamp_ns: int) -> float:
        """Seconds from the last verified scan to ``stamp_ns`` (0 before any)."""
        if self.last_verified_ns is None:
            return 0.0
        return max(0.0, (int(stamp_ns) - self.last_verified_ns) * 1e-9)

    def _reject(self, scan: Scan, pair: _Pair, deskew_ms: float) -> OdometryStep:
        """A pair that failed verification: the pose predicted from the last verified scan,
        its covariance inflated and growing with the outage (see the class docstring); the
        scan becomes the candidate anchor."""
        E, E_inv = self.extrinsic, self._extrinsic_inv
        target, est = pair.target, pair.estimate
        last = self._history[-1] if self._history else self.buffer.newest()
        t = max(0.0, (scan.stamp_ns - last.stamp_ns) * 1e-9)
        horizon = self.max_prior_gap_ns * 1e-9
        xi = self.velocity(last.stamp_ns)     # the last velocity (None: unknown)
        unknown = xi is None
        if unknown:
            xi = np.zeros(6)
        # extrapolated up to the horizon, then held: never back towards the last verified pose
        pose_lidar = orthonormalize(last.pose_lidar @ se3_exp(xi * min(t, horizon)))
        pub = self._at_stamp(pose_lidar, scan)
        # inflated from the last ACCEPTED pose (consecutive rejects do not compound): the
        # last pose covariance and pair covariance times reject_inflation, then floored; then
        # the outage's growth (see the class docstring), isotropic per block
        acc, ang = self.outage_accel
        held = max(0.0, t - horizon)
        var_p = (0.5 * acc * t * t) ** 2 + (np.linalg.norm(xi[:3]) * held) ** 2
        var_r = (0.5 * ang * t * t) ** 2 + (np.linalg.norm(xi[3:]) * held) ** 2
        u_p, u_r = self.unknown_speed if unknown else (0.0, 0.0)
        var_p += (u_p * t) ** 2
        var_r += (u_r * t) ** 2
        growth = np.diag([var_p] * 3 + [var_r] * 3)
        lidar_cov = floor_covariance(self.reject_inflation * (self.pose_cov + self._last_pair_cov),
                                     self.reject_covariance)
        last_cov = conjugate_covariance(self.pose_lidar, self.pose_cov, E)
        pose_cov = floor_covariance(conjugate_covariance(pose_lidar, lidar_cov, E)
                                    + self.reject_inflation * last_cov,
                                    self.reject_covariance) + growth
        lidar_cov = lidar_cov + growth
        dt = (scan.stamp_ns - target.stamp_ns) * 1e-9
        v = self._last_twist
        twist = v.copy() if held == 0.0 else np.zeros(6)
        vv = float(v[:3] @ v[:3]) if held > 0.0 else 0.0
        ww = float(v[3:] @ v[3:]) if held > 0.0 else 0.0
        twist_cov = np.diag([(acc * t) ** 2 + vv + u_p ** 2] * 3
                            + [(ang * t) ** 2 + ww + u_r ** 2] * 3)
        step = OdometryStep(
            index=self.n_frames, stamp_ns=scan.stamp_ns, frame_id=scan.frame_id,
            pose_lidar=pub, pose=E @ pub @ E_inv, pose_cov=pose_cov, twist=twist,
            accepted=False, reason=est.reason or "rejected", target_index=target.index,
            target_stamp_ns=target.stamp_ns, dt_s=dt, registration_ms=float(pair.ms),
            outage_s=self.outage_s(scan.stamp_ns), twist_cov=twist_cov,
            estimate=est, info=est.extra if getattr(est, "extra", None) is not None else est)
        self._anchor = Frame(self.n_frames, scan, pose_lidar, lidar_cov)
        self.n_rejected += 1
        return self._record(step, self.pose_lidar, self.pose_cov, deskew_ms)

    # ------------------------------------------------------------------ state changes
    def _track(self, frame: Frame, restart: bool = False) -> None:
        """A verified frame joins the pair buffer and the velocity history (``restart``:
        both start over from it, at re-anchoring); ``reset`` empties them."""
        if restart:
            self.buffer.clear()
            self._history.clear()
        self.buffer.push(frame)
        self._history.append(frame)

    def _commit(self, frame: Frame, step: OdometryStep) -> float:
        """A verified scan: tracked, the outage over, into the local map -> ms of the map
        insertion."""
        self._track(frame)
        self._anchor = None
        self.last_verified_ns = frame.stamp_ns
        self._last_twist = step.twist
        t0 = time.perf_counter()
        self.map.insert(frame.scan, frame.pose_lidar)
        return (time.perf_counter() - t0) * 1e3 if self.map.enabled else 0.0

    def _record(self, step: OdometryStep, pose_lidar: np.ndarray, pose_cov: np.ndarray,
                deskew_ms: float) -> OdometryStep:
        """The odometry's state after this scan: its stamp and frame id, the pose it holds
        (registration frame) and the step published."""
        step.deskew_ms = deskew_ms
        self.n_frames += 1
        self.last_stamp_ns = step.stamp_ns
        self.frame_id = step.frame_id
        self.pose_lidar = pose_lidar
        self.pose_cov = pose_cov
        self.last_step = step
        return step


def _compensate(scan: Scan, xi: np.ndarray) -> bool:
    """Deskew one scan's points to mid-sweep under the body twist ``xi`` (6,) -> whether it
    did (a scan without per-point times, or already deskewed, is left as it is)."""
    if scan.times is None or scan.deskewed or not len(scan.times):
        return False
    t_mid = sweep_mid(scan.times)
    scan.raw_points = scan.points
    scan.points = motion_compensate(scan.points, scan.times - t_mid, xi)
    scan.to_stamp = se3_exp(-t_mid * xi)
    scan.deskewed = True
    return True
