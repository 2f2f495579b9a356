"""The tracking lane: every scan registered against a local map, at the sensor's rate; and the
gap pairs it hands to the network lane. The ROS-free core of the node.

Nothing here imports rclpy: the node (``regformer_ros.ros.node``) is glue around these pieces,
and they are unit-tested on their own with an injected ``register`` function.

Two lanes (``docs/pipeline/lanes.md``; LOAM and ORB-SLAM split their work the same way)
    The tracking lane (:meth:`Odometry.process`, every scan): admit -> deskew -> one
    registration seeded by the best prediction (constant velocity, or the newest verified
    network pair's when tracking has none) -> verify -> the odometry pose. It never runs the
    network. The network lane (``odometry.lanes``, the gap pairs): RegFormer proposes, GICP
    refines and verifies a pair (scan i against scan i - gap), and :meth:`Odometry.apply`
    turns its answer into a published relative pose, a check of the tracked chain between the
    two scans, and a re-anchoring of tracking when tracking had lost the scan. In the node the
    network lane runs in its own process and takes the newest pair whenever it is free; in
    ``regformer run`` / ``eval`` every pair goes through it, in order (deterministic).

Tracking
    With a ``RegistrationPipeline`` in odometry mode "local_map" (the default) each scan's
    fine cloud is aligned against a local map of recent verified scans (VGICP,
    ``local_map.StreamMap``) from its predicted pose, and the result is verified against the
    last verified scan (``RegistrationPipeline.check``: structure inliers, free space,
    degeneracy, the covariance bound). In mode "pairs", and with a plain register function,
    the scan is registered against the last verified scan itself (``pipeline.track``).

Pairing (``PairBuffer``) of the network lane
    Verified scans are numbered 0, 1, 2, ... (every admitted scan gets a number; rejected and
    dropped scans are not held). Scan i is paired with the verified scan ``gap`` verified
    scans before it. The first scans, which have no scan ``gap`` before them, are paired with
    the *oldest* scan still held, i.e. scan 0: with gap = 3, scans 1, 2 and 3 all pair with
    scan 0, scan 4 with 1, 5 with 2. Scan 0 has no pair: its pose is the identity (the odom
    frame is the base frame at scan 0). A scan tracking rejected is paired too: a verified
    pair re-anchors tracking there.

Poses
    A registration of a SOURCE scan (the newer one, i) against a TARGET scan (the older one,
    j) returns T_ts, mapping source points into the target's frame, both in the LiDAR frame.
    The accumulated LiDAR pose is ``P_i = P_j @ T_ts``. With the LiDAR -> base extrinsic E
    (``p_base = E p_lidar``), base poses and base relative motions are the conjugates
    ``E P E^-1`` and ``E T E^-1``.

Twist
    ``twist_from_relative(T_rel, dt)``: the constant body twist that moves the child frame by
    T_rel (base frame, the last verified scan -> this scan) in dt seconds, i.e.
    ``log(T_rel) / dt``: linear (m/s) and angular (rad/s) velocity in the child (base) frame,
    as nav_msgs/Odometry wants it.

Time and frames
    A scan whose stamp is not strictly after the last scan's stamp (duplicate or backwards) is
    rejected, as is a scan whose frame id differs from the first scan's (``reset()`` forgets
    both). Rejections raise :class:`ScanRejected` with a one-line reason and a ``kind``
    ("stamp", "frame", "points", "registration"); the state is left unchanged.

Where the rest lives: SE(3), twists, pose covariances and deskewing (``motion_compensate``) in
``geometry``; the network lane in ``lanes``; the node's latest-wins slot and statistics in
``slot`` and ``stats``.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Deque, Dict, List, Optional, Sequence, Tuple

import numpy as np

from .heading import HeadingConfig, HeadingEstimator, parse_heading
from .local_map import StreamMap
from ..geometry import (check_transform, compose_covariance, conjugate_covariance,
                        covariance_diagonal, covariance_in_frame, covariance_upper_bound,
                        floor_covariance, invert_transform, largest_sigmas, motion_compensate,
                        orthonormalize, perturb, pose_difference, se3_exp, se3_log, sweep_mid,
                        twist_from_relative)
from ..protocol import WRONG_POSE_DEG, WRONG_POSE_M
from ..registration.pipeline import FunctionPipeline, PairEstimate, Scan

__all__ = [
    "ScanRejected",
    "Frame",
    "OdometryStep",
    "PairJob",
    "PairStep",
    "PairBuffer",
    "Odometry",
    "stamp_problem",
    "frame_problem",
    "CHAIN_GATE",
    "fuse_with_chain",
]

#: Kinds of rejection reported by ScanRejected.kind (and counted by Stats).
REJECT_KINDS = ("stamp", "frame", "points", "registration", "verification",
                "tf")      # tf: the node waits for the LiDAR mount in TF (extrinsic_from_tf)

#: A network pair whose motion differs from the tracked chain between its two scans by more
#: than this squared Mahalanobis distance (6 dof, under the sum of both covariances, the
#: chain's floored by CHAIN_DRIFT) disagrees with tracking (chi-square, 6 dof, p = 0.999):
#: counted (``n_pairs_inconsistent``) and not published as verified (``Odometry(chain_gate)``,
#: this by default; issue 35).
CHAIN_GATE = 22.46
#: The chain's covariance for that check is the sum of its tracking steps', which is
#: optimistic on real scans (it refused 10 of 96 right gap-1 pairs of the real HDL-32E drive:
#: docs/pipeline/lanes.md, "Accuracy"); it is floored by the drift of gap-1 LiDAR odometry over
#: the chain's path length L: sigma = CHAIN_DRIFT x L per translation axis and
#: CHAIN_DRIFT_DEG_PER_M x L per rotation axis (1 % and 0.01 deg/m: the scale of the KITTI
#: odometry benchmark's translation and rotation errors of LiDAR odometry).
CHAIN_DRIFT = 0.01
CHAIN_DRIFT_DEG_PER_M = 0.01
#: ... and the check adds a floor for what two registrations of real scans disagree by
#: whatever their covariances say (sigma per axis: 5 cm, 0.2 deg; the real HDL-32E drive's
#: two references disagree by 5 cm at gap 1; without it the check refused 8 of 96 right
#: gap-1 pairs there, docs/verification/chain.md): a bias of decimetres is still refused
CHAIN_CHECK_FLOOR_M = 0.05
CHAIN_CHECK_FLOOR_DEG = 0.2
#: A pair the verifier refused because the scans alone cannot tell it (``refine``'s kinds
#: overlap, degenerate, ambiguous) gets this sigma (m) along its weakest translation
#: direction before it is fused with the chain: that direction comes from the chain, the
#: others from the pair (issue 35: degeneracy as information, not as a veto).
WEAK_AXIS_SIGMA_M = 10.0
#: A tracking step verified with a weakly constrained direction (the verifier's
#: ``constraint_share`` under TRACK_WEAK_SHARE, twice its refusal bound) gets variance
#: (TRACK_WEAK_SIGMA_PER_M x its motion)^2 added along that direction: the VGICP Hessian
#: does not see the degeneracy the verifier measures (on a sparse straight road the chain
#: slid 1 m along it in 10 scans with a 5 cm sigma: docs/verification/chain.md), and the
#: chain check and fusion need the chain's covariance honest there.
TRACK_WEAK_SHARE = 0.06
TRACK_WEAK_SIGMA_PER_M = 0.1
#: A pair fused with the chain is published only where the fusion pins it: translation sigma
#: (largest) at most a third of ``protocol.WRONG_POSE_M`` (so that 3 sigma stays a right
#: pose), rotation sigma a third of ``WRONG_POSE_DEG``; a chain that drifted along a long
#: degenerate stretch (its own sigma 0.3 m) settles nothing.
FUSED_MAX_SIGMA_M = WRONG_POSE_M / 3
FUSED_MAX_SIGMA_DEG = WRONG_POSE_DEG / 3
#: The refusal kinds the chain can settle (free space and divergence say the pose is wrong).
CHAIN_SETTLES = ("overlap", "degenerate", "ambiguous")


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
# frames, steps and pairs
# --------------------------------------------------------------------------------------------

@dataclass
class Frame:
    """One scan as the odometry holds it.

    Attributes:
        index: frame number (0 after a reset).
        scan: the admitted scan (``pipeline.Scan``: points plus its encoding / GICP geometry).
        pose_lidar: (4, 4) float64 pose of the scan's registration frame in the odom frame
            (the LiDAR at mid-sweep when deskewed; a prediction when not ``verified``).
        pose_cov: (6, 6) covariance of pose_lidar (odom frame, ROS order).
        verified: its pose was verified (tracking, or a verified network pair re-anchored it).
        tracked_from: the index of the frame its pose was registered from (None: scan 0 or a
            restart).
        step_cov: (6, 6) covariance of that registration, in the ``tracked_from`` frame.
    """

    index: int
    scan: Scan
    pose_lidar: np.ndarray
    pose_cov: np.ndarray
    verified: bool = True
    tracked_from: Optional[int] = None
    step_cov: Optional[np.ndarray] = None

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
    """Holds the last ``gap`` verified frames; the oldest one is the next scan's pair target.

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
        """The frame the next scan pairs with (None while empty)."""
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
class PairJob:
    """A gap pair for the network lane (``odometry.lanes``): register ``source`` (the newer
    scan) against ``target`` (the older, verified one).

    Attributes:
        epoch: the odometry's reset count when it was made (a result of an older epoch is
            dropped by :meth:`Odometry.apply`).
        source, target: the two frames (their scans carry what was computed from them).
        prior: (4, 4) T_ts of the tracked chain between them, registration frames: a proposal
            beside the network's (a prediction when the source was not verified).
        prior_cov: (6, 6) its covariance in the target frame, None when the source's pose is a
            prediction (then the pair result is not checked against it).
        heading_deg: the driving direction the network's input is turned by.
    """

    epoch: int
    source: Frame
    target: Frame
    prior: np.ndarray
    prior_cov: Optional[np.ndarray]
    heading_deg: float = 0.0

    @property
    def indices(self) -> Tuple[int, int]:
        """(target index, source index)."""
        return self.target.index, self.source.index


@dataclass
class OdometryStep:
    """What the tracking lane made of one scan (construct with keywords).

    Attributes:
        index: frame number of the scan (0 = the first after start/reset).
        stamp_ns: the scan's stamp (every output of this scan carries it).
        frame_id: the scan's LiDAR frame id.
        accepted: False when tracking failed verification: then ``relative`` is None, the pose
            is the constant-velocity prediction and ``pose_cov`` is inflated (publish it only
            flagged as a prediction, or not at all).
        reason: why it was rejected ("" when accepted).
        target_index, target_stamp_ns: the verified scan it was tracked from (None for scan 0).
        relative_lidar: (4, 4) the tracking step T_ts from that scan, LiDAR frame at the stamps
            (None for scan 0 and rejected scans).
        relative: (4, 4) the same motion in the base frame, ``E T_ts E^-1``:
            ``pose = pose_of(target_index) @ relative``.
        relative_cov: (6, 6) covariance of ``relative`` (ROS order, in the target base frame).
        pose_lidar: (4, 4) LiDAR pose in the odom frame at the stamp.
        pose: (4, 4) base pose in the odom frame.
        pose_cov: (6, 6) covariance of ``pose`` (odom frame, ROS order).
        twist: (6,) linear (m/s) and angular (rad/s) velocity in the base frame.
        dt_s: stamp difference to the target in seconds (None for scan 0).
        registration_ms: time of tracking's registration (alignment and check).
        preprocess_ms: its GICP preprocessing of the scan (fine cloud).
        deskew_ms, map_ms: time spent on motion compensation and inserting into the map.
        reanchored: True when this scan re-anchored tracking at a candidate anchor (a
            rejected scan before it) after rejected scans.
        outage_s: seconds since the last verified scan (0 when this one is verified): how long
            the published pose has been a prediction.
        twist_cov: (6, 6) covariance of ``twist`` during an outage (None when verified: the
            node derives it from the relative covariance).
        score: tracking's verification score (structure inlier fraction; NaN unscored).
        estimate: a registration's ``PairEstimate`` where tracking ran one (mode "pairs",
            a plain register function, the anchor), else None.
        info: a custom registration function's own result (``FunctionPipeline``), else the
            estimate.
        job: the gap pair this scan closes, for the network lane (None for scan 0).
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
    preprocess_ms: float = 0.0
    deskew_ms: float = 0.0
    map_ms: float = 0.0
    reanchored: bool = False
    outage_s: float = 0.0
    twist_cov: Optional[np.ndarray] = None
    score: float = float("nan")
    estimate: Any = None
    info: Any = None
    job: Optional[PairJob] = None
    heading_note: str = ""

    def stage_ms(self) -> Dict[str, float]:
        """Milliseconds of this scan per stage of the tracking lane: deskew, GICP
        preprocessing, tracking (alignment + check), map insertion (what ``regformer bench``
        and the node's diagnostics report)."""
        return {"deskew_ms": self.deskew_ms, "track_preprocess_ms": self.preprocess_ms,
                "track_ms": self.registration_ms, "map_ms": self.map_ms}


@dataclass
class PairStep:
    """What the network lane's answer for one gap pair became (:meth:`Odometry.apply`).

    Attributes:
        target_index, source_index: the two scans (older, newer); their stamps
            ``target_stamp_ns``, ``source_stamp_ns``, and the frame id.
        accepted: the pair is published as a verified relative pose (verified by GICP, and
            consistent with the tracked chain where both scans were tracked).
        verified: GICP verified it (False with refine "none": the network's own estimate,
            published with the fallback covariance).
        reason: why it is not published ("" when accepted).
        relative_lidar: (4, 4) T_ts at the stamps, LiDAR frame (None unless accepted).
        relative: (4, 4) the same in the base frame (``pose_source = pose_target @ relative``).
        relative_cov: (6, 6) its covariance (ROS order, the target's base frame).
        chain_distance: squared Mahalanobis distance of the pair result from the tracked chain
            (NaN where not checked: a source tracking had not verified, refine none).
        from_chain: the verifier refused the pair as one the scans alone cannot tell (its
            ``refine`` kind: overlap, degenerate, ambiguous); it agreed with the tracked chain,
            and the published pose is the two fused (its weakest direction from the chain),
            with the fused covariance. "" for a pair verified on its own.
        reanchored: tracking had lost the source scan; it resumed from the pose this pair
            gave it.
        estimate: the lane's ``PairEstimate`` (network levels, seed, score, timings).
    """

    target_index: int
    source_index: int
    target_stamp_ns: int
    source_stamp_ns: int
    frame_id: str
    accepted: bool
    verified: bool
    reason: str = ""
    relative_lidar: Optional[np.ndarray] = None
    relative: Optional[np.ndarray] = None
    relative_cov: Optional[np.ndarray] = None
    chain_distance: float = float("nan")
    from_chain: str = ""
    reanchored: bool = False
    estimate: Any = None

    @property
    def dt_s(self) -> float:
        return (self.source_stamp_ns - self.target_stamp_ns) * 1e-9

    def stage_ms(self) -> Dict[str, float]:
        """Milliseconds of the network lane on this pair: projection, encoder, BAT + heads,
        GICP preprocessing (in the lane's own process: from the tracking lane's cloud, as the
        scans arrive), refine + verify."""
        est = self.estimate
        split = getattr(est, "network_split", None) or {}
        return {"projection_ms": split.get("projection_ms", 0.0),
                "encoder_ms": split.get("encoder_ms", 0.0),
                "bat_heads_ms": split.get("pair_ms", 0.0),
                "refine_preprocess_ms": (getattr(est, "preprocess_ms", 0.0)
                                         + split.get("intake_ms", 0.0)),
                "refine_ms": getattr(est, "refine_ms", 0.0)}


RegisterFn = Callable[[np.ndarray, np.ndarray], Any]


@dataclass
class _Track:
    """One registration of the stream's new scan by the tracking lane.

    Attributes:
        target: the verified frame it was registered from.
        transform: (4, 4) T_ts (target -> scan), registration frames.
        accepted, reason: the verdict.
        covariance: (6, 6) of transform in the target frame (None: the fallback applies).
        ms, preprocess_ms: wall time of the registration and of the scan's preprocessing.
        score: the verification score.
        estimate: the ``PairEstimate`` where a pair registration ran (else None).
        reanchored: the target is the candidate anchor, and tracking restarted from it.
    """

    target: Frame
    transform: np.ndarray
    accepted: bool
    reason: str = ""
    covariance: Optional[np.ndarray] = None
    ms: float = 0.0
    preprocess_ms: float = 0.0
    score: float = float("nan")
    estimate: Any = None
    reanchored: bool = False


#: Default relative-pose covariance diagonal when the registration gives none (refine none).
DEFAULT_RELATIVE_FALLBACK = (0.0025, 0.0025, 0.0025, 2.5e-5, 2.5e-5, 2.5e-5)
#: Default floor of every relative-pose covariance diagonal (GICP's can be optimistic).
DEFAULT_RELATIVE_FLOOR = (1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6)
#: Frames kept beyond the pair buffer, so that a network-lane answer that comes back late
#: still finds its scans (the node's lane answered within 0.5-1.5 s on 2 cores: 5-15 scans;
#: each frame holds its scan's points and GICP clouds, a few MB).
_RECENT_EXTRA = 24


class Odometry:
    """The tracking lane over a stream of scans, and its gap pairs for the network lane.

    Args:
        pipeline: a ``pipeline.RegistrationPipeline`` (``admit``, ``preprocess``, ``check``,
            ``track``, ``register``), or a plain ``register(source, target)`` function
            returning a (4, 4) T_ts or an object with a ``transform`` attribute (wrapped in
            ``pipeline.FunctionPipeline``: tracking then registers each scan against the last
            verified one with it). Source is the newer scan, target the older one. A
            ValueError, ArithmeticError or RuntimeError from it rejects the scan (kind
            "registration"; an ``InsufficientPointsError`` is a ValueError).
        gap: pair distance of the network lane, in verified scans (>= 1; see the module
            docstring).
        extrinsic: (4, 4) LiDAR -> base transform E (identity by default). With a
            ``RegistrationPipeline`` its rotation R is applied to the scans first
            (``set_mount``: a tilted or inverted LiDAR registers as a level one); poses and
            ``pose_lidar`` are then those of the level frame R (LiDAR), and ``extrinsic`` is the
            translation alone. A plain register function works in the LiDAR frame as given.
        level: False registers in the LiDAR frame as given also with a pipeline.
        prepare: with a plain function only: ``prepare(points) -> points`` run on every scan
            first (ValueError rejects the scan with kind "points").
        relative_fallback: (6,) covariance diagonal of a registration that gives none.
        relative_floor: (6,) floor of every registration covariance diagonal.
        reject_inflation: a rejected scan's pose covariance is at least this factor (>= 100)
            times the last verified scan's pose covariance (plus as much of the last step's
            covariance), and at least ``reject_covariance`` (6,) on the diagonal.
        reject_covariance: (6,) diagonal floor of a rejected scan's pose covariance.
        max_prior_gap_s: no constant-velocity prediction for a scan more than this many
            seconds after the last verified one (the motion since is unknown).
        unknown_speed: (m/s, rad/s) the motion a rejected scan's covariance allows for while
            no velocity is known (see "Outages" below). 20 m/s covers a road vehicle at
            72 km/h; a slower robot can give its own top speed.
        outage_accel: (m/s^2, rad/s^2) the unknown acceleration an outage's covariance allows
            for (see "Outages" below).
        deskew: motion-compensate scans that carry per-point times (``Scan.times``) with the
            velocity before they are registered (as KISS-ICP does), to mid-sweep (see
            ``_deskew``). Scans without times are untouched.
        deskew_passes: 1 (default) deskews with the predicted velocity only; 2 deskews a
            verified scan again from its raw points with its own tracked motion, aligns it
            once more from there and inserts that into the map (a second GICP preprocessing
            per scan: for rolling-shutter scans at speed).
        heading: the driving direction in the (level) LiDAR frame, which the network's input
            is turned by (``PairJob.heading_deg``; ``odometry.heading``): "auto" (default)
            measures it from the straight verified tracking steps (decided after
            ``heading_config.min_travel_m``, revised while the evidence changes), with a GICP
            pipeline only, and is 0 when a mount other than the identity is set (the scans
            are turned by it); a number (degrees) sets it; "off" turns nothing.
            :meth:`reset` measures it again.
        heading_config: when "auto" decides (``heading.HeadingConfig``).
        chain_gate: a network pair farther than this (squared Mahalanobis, 6 dof) from the
            tracked chain between its scans is not published as verified (default
            :data:`CHAIN_GATE`); None publishes it anyway and only counts it. It also bounds
            the fusion of a pair the verifier could not settle alone (:meth:`apply`).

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
    twist's u^2). A rejected scan never enters the local map.

    Re-anchoring, two ways:

    - by the network lane (:meth:`apply`): a verified pair whose source tracking had not
      verified, while tracking has verified nothing newer, gives that scan its pose (the
      target's times the pair's motion); tracking resumes from it. This is how large motion
      at the start, after a drop or a stamp gap is recovered: the network survives motion
      from which the map alignment diverges.
    - at a candidate anchor: a rejected scan is kept as the candidate anchor; the next scan
      is tracked as usual first, and when that is rejected too, registered against the
      anchor (``pipeline.track``): if that verifies, tracking restarts there (the map too),
      so odometry resumes after a jump (a kidnapped sensor, a bag that skips to another
      place) instead of failing forever, while a single bad scan between good ones is simply
      skipped.

    Not thread-safe: the node serialises :meth:`process`, :meth:`apply` and :meth:`reset`.
    """

    def __init__(self, pipeline: Any, gap: int = 1, extrinsic: Optional[np.ndarray] = None,
                 prepare: Optional[Callable[[np.ndarray], np.ndarray]] = None,
                 relative_fallback: Sequence[float] = DEFAULT_RELATIVE_FALLBACK,
                 relative_floor: Sequence[float] = DEFAULT_RELATIVE_FLOOR,
                 reject_inflation: float = 100.0,
                 reject_covariance: Sequence[float] = (1.0, 1.0, 1.0, 0.1, 0.1, 0.1),
                 max_prior_gap_s: float = 1.0, outage_accel: Sequence[float] = (3.0, 1.0),
                 unknown_speed: Sequence[float] = (20.0, 1.0),
                 deskew: bool = True, deskew_passes: int = 1, level: bool = True,
                 heading: Any = "auto", heading_config: HeadingConfig = HeadingConfig(),
                 chain_gate: Optional[float] = CHAIN_GATE):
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
        self.relative_fallback = np.diag(covariance_diagonal("relative_fallback", relative_fallback))
        self.relative_floor = covariance_diagonal("relative_floor", relative_floor)
        if not reject_inflation >= 100:
            raise ValueError(f"reject_inflation must be >= 100, got {reject_inflation}")
        self.reject_inflation = float(reject_inflation)
        self.reject_covariance = covariance_diagonal("reject_covariance", reject_covariance)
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
        if chain_gate is not None and not (math.isfinite(chain_gate) and chain_gate > 0):
            raise ValueError(f"chain_gate must be > 0 (or None: off), got {chain_gate}")
        self.chain_gate = None if chain_gate is None else float(chain_gate)
        #: the local map of this stream (the one place it changes; no-op without one)
        self.map = StreamMap(self.pipeline)
        self._set_heading_mode(parse_heading(heading), heading_config)
        self.epoch = 0
        self.reset()

    def _set_heading_mode(self, mode: Any, config: HeadingConfig) -> None:
        self._heading_mode, self._heading_config = mode, config
        self._reset_heading()

    def set_heading(self, heading: Any) -> None:
        """Change the heading setting ("auto", "off" or degrees; ``parse_heading``) from the
        next pair on; "auto" measures again. Raises ValueError."""
        self._set_heading_mode(parse_heading(heading), self._heading_config)

    @property
    def mount_known(self) -> bool:
        """Whether a LiDAR mount (extrinsic) other than the identity was set."""
        return not np.allclose(self.mount, np.eye(4))

    def _reset_heading(self) -> None:
        """The heading from its mode: "auto" measures from scratch (0 until decided), or is 0
        when the mount is known; a number is kept; "off" is 0."""
        mode = getattr(self, "_heading_mode", None)
        if mode is None:
            return                      # set_extrinsic at construction, before the mode
        #: the driving direction the network's input is turned by (degrees; lanes apply it)
        self.heading_deg = 0.0
        #: measures the driving direction while heading is "auto", else None
        self.heading_estimator = None
        if mode == "auto":
            if getattr(self.pipeline, "mode", "none") == "gicp" and not self.mount_known:
                self.heading_estimator = HeadingEstimator(self._heading_config)
        elif mode != "off":
            self.heading_deg = float(mode)

    def describe_heading(self) -> str:
        """One line: how the heading is set now."""
        mode = self._heading_mode
        if mode == "auto" and self.heading_estimator is not None:
            return self.heading_estimator.describe()
        if mode == "auto" and self.mount_known:
            return ("driving direction: the base's +x (the LiDAR mount is known; the scans are "
                    "turned by it)")
        if mode == "auto":
            return "driving direction: not measured (refine none); the scans as they are"
        if mode == "off":
            return "driving direction: off (the scans as they are)"
        return f"driving direction: {self.heading_deg:+.1f} deg in the LiDAR frame (given)"

    def _observe_heading(self, T: np.ndarray, step: OdometryStep) -> None:
        """A verified tracking step for the heading estimator; a note when it decides or
        revises the heading."""
        if self.heading_estimator is None:
            return
        h = self.heading_estimator.add(T, 1)
        if h is None:
            return
        self.heading_deg = float(h)
        step.heading_note = self.heading_estimator.describe()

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
        self._reset_heading()

    def set_relative_covariances(self, fallback: Sequence[float], floor: Sequence[float]
                                 ) -> None:
        """Replace ``relative_fallback`` and ``relative_floor`` (6,) from the next scan on."""
        self.relative_fallback = np.diag(covariance_diagonal("relative_fallback", fallback))
        self.relative_floor = covariance_diagonal("relative_floor", floor)

    @property
    def gap(self) -> int:
        return self.buffer.gap

    def reset(self) -> None:
        """Forget every scan: the next scan is scan 0 again, at the identity pose. Network
        answers to pairs made before it are dropped (:attr:`epoch`)."""
        self.epoch += 1
        self._reset_heading()
        self.buffer.clear()
        self.n_frames = 0
        self.last_stamp_ns: Optional[int] = None
        self.frame_id: Optional[str] = None
        self.pose_lidar = np.eye(4)
        self.pose_cov = np.zeros((6, 6))
        self.last_step: Optional[OdometryStep] = None
        self._history: Deque[Frame] = deque(maxlen=2)   # last two verified frames (velocity)
        self._recent: Deque[Frame] = deque(maxlen=self.gap + _RECENT_EXTRA)  # every frame
        self.last_verified_ns: Optional[int] = None     # stamp of the newest verified scan
        self._last_twist = np.zeros(6)                  # its twist (base frame)
        self._anchor: Optional[Frame] = None            # newest rejected scan
        self._outage_cov: Optional[np.ndarray] = None   # the outage's last pose covariance
        self._pair_velocity: Optional[Tuple[np.ndarray, int]] = None  # (xi, stamp ns)
        # the last verified step's covariance: a rejected scan inflates it
        self._last_step_cov = np.diag(self.relative_floor)
        self.n_rejected = 0           # scans tracking rejected
        self.n_reanchored = 0         # re-anchorings at a candidate anchor
        self.n_pairs = 0              # network-lane answers applied
        self.n_pairs_accepted = 0     # ... published as verified relative poses
        self.n_pairs_inconsistent = 0  # ... verified by GICP, beyond CHAIN_GATE from tracking
        self.n_pairs_from_chain = 0   # ... refused alone, settled with the tracked chain
        self.n_pairs_reanchored = 0   # ... that re-anchored tracking
        self.map.clear()

    @property
    def pose(self) -> np.ndarray:
        """(4, 4) current base pose in the odom frame."""
        return self.extrinsic @ self.pose_lidar @ self._extrinsic_inv

    @property
    def _last(self) -> Optional[Frame]:
        """The newest verified frame (tracking goes on from it)."""
        return self._history[-1] if self._history else None

    def check(self, stamp_ns: int, frame_id: str) -> None:
        """Raise ScanRejected if a scan with this stamp / frame id cannot be accepted now."""
        problem = stamp_problem(self.last_stamp_ns, int(stamp_ns))
        if problem:
            raise ScanRejected("stamp", problem)
        problem = frame_problem(self.frame_id, str(frame_id))
        if problem:
            raise ScanRejected("frame", problem)

    def predict(self, stamp_ns: int) -> Optional[np.ndarray]:
        """Constant-velocity registration-frame pose at ``stamp_ns`` from the last verified
        scan (None while no velocity is known)."""
        xi = self.velocity(stamp_ns)
        if xi is None:
            return None
        b = self._last
        return b.pose_lidar @ se3_exp(xi * ((stamp_ns - b.stamp_ns) * 1e-9))

    def velocity(self, stamp_ns: int) -> Optional[np.ndarray]:
        """(6,) body twist (v, w) in the LiDAR frame: of the last two verified scans, else of
        the newest verified network pair; None when unknown or older than max_prior_gap."""
        if len(self._history) == 2:
            a, b = self._history
            dt = (b.stamp_ns - a.stamp_ns) * 1e-9
            if dt > 0 and stamp_ns - b.stamp_ns <= self.max_prior_gap_ns:
                return se3_log(invert_transform(a.pose_lidar) @ b.pose_lidar) / dt
        if self._pair_velocity is not None and self._last is not None:
            xi, at = self._pair_velocity
            if stamp_ns - at <= self.max_prior_gap_ns \
                    and stamp_ns - self._last.stamp_ns <= self.max_prior_gap_ns:
                return xi
        return None

    # ------------------------------------------------------------------ the tracking lane
    def process(self, points: Any, stamp_ns: int, frame_id: str = "") -> OdometryStep:
        """Take one scan (N, 3|4) or a ``pipeline.Scan``.

        Returns the step (``accepted`` False when tracking failed verification; ``job`` the
        gap pair it closes), or raises ScanRejected when the scan cannot be used at all
        (then nothing changes).

        One named step each. The pair buffer and the velocity history change only in
        ``_commit`` (and at re-anchoring), the local map only through ``self.map``, the held
        pose and stamp only in ``_record``; the candidate anchor and the outage's start in
        ``_commit`` / ``_reject``.
        """
        scan = self._admit(points, int(stamp_ns), str(frame_id))     # clean, or ScanRejected
        deskew_ms = self._deskew(scan)                                # to mid-sweep
        if self._last is None:
            return self._first(scan, deskew_ms)
        track = self._track_with_anchor(scan)                         # verified, or not
        target = self.buffer.target()                                 # the scan `gap` before
        if not track.accepted:
            step = self._reject(scan, track, deskew_ms)               # predicted, inflated
        else:
            step = self._accept(scan, track, deskew_ms)               # published
        step.job = self._job(self._recent[-1], target)
        return step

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
        held scans, so that a registration never mixes a raw scan with a deskewed one) ->
        ms spent.

        Mid-sweep, not the stamp: deskewing to the stamp shifts the whole scan rigidly by
        t_mid * (velocity error); the registration absorbs that shift, the next velocity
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
        """Every frame held (recent, pair buffer, velocity history; each once)."""
        held: List[Frame] = []
        for f in (*self._recent, *self.buffer.frames(), *self._history):
            if not any(f is g for g in held):
                held.append(f)
        return tuple(held)

    def _track_with_anchor(self, scan: Scan) -> _Track:
        """The scan tracked from the last verified frame; when that fails verification and
        a rejected scan is waiting as the candidate anchor, against the anchor too: if that
        verifies, tracking re-anchors there (see the class docstring)."""
        track = self._track(scan, self._last, self.predict(scan.stamp_ns))
        if track.accepted or self._anchor is None:
            return track
        anchor = self._anchor
        try:
            again = self._register(scan, anchor, None)
        except ScanRejected:
            return track
        again.ms += track.ms
        if not again.accepted:
            return track
        # re-anchor: tracking restarts from the rejected scan at its predicted pose
        self._history.clear()
        self.buffer.clear()
        anchor.verified, anchor.tracked_from = True, None
        self._history.append(anchor)
        self.buffer.push(anchor)
        self.map.restart([(anchor.scan, anchor.pose_lidar)])
        self.n_reanchored += 1
        again.reanchored = True
        return again

    def _track(self, scan: Scan, last: Frame, predicted: Optional[np.ndarray]) -> _Track:
        """Tracking's registration of ``scan`` from the verified frame ``last``: against the
        local map where there is one, else against ``last`` itself."""
        if not self.map.enabled:
            prior = None if predicted is None else invert_transform(last.pose_lidar) @ predicted
            return self._register(scan, last, prior)
        guess = last.pose_lidar if predicted is None else predicted
        t0 = time.perf_counter()
        pre0 = scan.geometry.ms if scan.geometry is not None else None
        try:
            aligned = self.map.align(scan, guess)
        except ValueError as exc:
            raise ScanRejected("registration", f"registration failed: "
                                               f"{type(exc).__name__}: {exc}") from None
        pre_ms = scan.geometry.ms if pre0 is None else 0.0
        T = orthonormalize(invert_transform(last.pose_lidar) @ aligned.pose)
        if aligned.outcome != "aligned":
            reason, score, cov = f"the map alignment {aligned.outcome}", float("nan"), None
        else:
            cov = (None if aligned.covariance is None
                   else covariance_in_frame(last.pose_lidar, aligned.covariance))
            reason, cand = self.pipeline.check(scan, last.scan, T, cov)
            score = cand.structure_inliers
            if cov is None and not reason:
                reason = "degenerate alignment (singular Hessian)"
            if not reason:
                cov = weak_direction_covariance(cov, T, cand)
        ms = (time.perf_counter() - t0) * 1e3 - pre_ms
        return _Track(last, T, not reason, reason, cov, ms, pre_ms, score)

    def _register(self, scan: Scan, target: Frame, prior: Optional[np.ndarray]) -> _Track:
        """A pair registration by the tracking lane (``pipeline.track``: geometry alone)."""
        t0 = time.perf_counter()
        try:
            est = self.pipeline.track(scan, target.scan, prior)
        except (ValueError, ArithmeticError, RuntimeError) as exc:
            raise ScanRejected("registration", f"registration failed: "
                                               f"{type(exc).__name__}: {exc}") from None
        ms = (time.perf_counter() - t0) * 1e3
        problem = check_transform(est.transform)
        if problem:
            raise ScanRejected("registration", problem)
        pre = getattr(est, "preprocess_ms", 0.0)
        return _Track(target, np.array(est.transform, dtype=np.float64), bool(est.accepted),
                      est.reason or ("" if est.accepted else "rejected"), est.covariance,
                      ms - pre, pre, float(getattr(est, "score", float("nan"))), est)

    def _second_pass(self, scan: Scan, track: _Track) -> Tuple[np.ndarray, float]:
        """``deskew_passes`` 2: the verified scan deskewed again from its raw points with
        its own tracked motion, and aligned once more from there -> (T_ts, ms); the first
        pass's T when it does not apply or does not verify."""
        dt_s = (scan.stamp_ns - track.target.stamp_ns) * 1e-9
        T = track.transform
        if (self.deskew_passes < 2 or not scan.deskewed or scan.raw_points is None
                or not 0 < dt_s * 1e9 <= self.max_prior_gap_ns or not self.map.enabled):
            return T, 0.0
        t0 = time.perf_counter()
        xi = se3_log(T) / dt_s
        t_mid = sweep_mid(scan.times)
        old = (scan.points, scan.to_stamp, scan.geometry)
        scan.points = motion_compensate(scan.raw_points, scan.times - t_mid, xi)
        scan.to_stamp = se3_exp(-t_mid * xi)
        scan.geometry = None
        scan.revision += 1
        last = track.target
        try:
            again = self._track(scan, last, last.pose_lidar @ T)
        except ScanRejected:
            again = None
        if again is None or not again.accepted:
            scan.points, scan.to_stamp, scan.geometry = old
            return T, (time.perf_counter() - t0) * 1e3
        track.covariance = again.covariance
        return again.transform, (time.perf_counter() - t0) * 1e3

    def _job(self, frame: Frame, target: Optional[Frame]) -> Optional[PairJob]:
        """The gap pair ``frame`` closes: against the verified scan ``gap`` verified scans
        before it (the oldest held one at the start)."""
        if target is None or target is frame:
            return None
        prior = invert_transform(target.pose_lidar) @ frame.pose_lidar
        cov = self._chain_covariance(target, frame) if frame.verified else None
        return PairJob(self.epoch, frame, target, prior, cov, self.heading_deg)

    def _chain_covariance(self, target: Frame, source: Frame) -> Optional[np.ndarray]:
        """(6, 6) covariance of the tracked motion target -> source (in the target frame),
        composed along the tracking steps between them; None when they are not linked by
        tracking (a restart in between)."""
        by_index = {f.index: f for f in self._recent}
        chain: List[Frame] = []
        f = source
        while f is not None and f.index != target.index:
            if f.tracked_from is None or f.step_cov is None:
                return None
            chain.append(f)
            f = by_index.get(f.tracked_from)
        if f is None:
            return None
        X, cov = np.eye(4), np.zeros((6, 6))
        prev = target
        for g in reversed(chain):
            T = invert_transform(prev.pose_lidar) @ g.pose_lidar
            cov = compose_covariance(X, cov, T, g.step_cov)
            X = X @ T
            prev = g
        return cov

    # --------------------------------------------------------------- publish decisions
    def _first(self, scan: Scan, deskew_ms: float) -> OdometryStep:
        """Scan 0 (or the first after a reset): the odom frame's origin."""
        E, E_inv = self.extrinsic, self._extrinsic_inv
        pose_lidar, pose_cov = np.eye(4), np.zeros((6, 6))
        step = OdometryStep(index=self.n_frames, stamp_ns=scan.stamp_ns,
                            frame_id=scan.frame_id, pose_lidar=pose_lidar,
                            pose=E @ pose_lidar @ E_inv, pose_cov=pose_cov,
                            twist=np.zeros(6))
        frame = Frame(self.n_frames, scan, pose_lidar, pose_cov)
        step.map_ms = self._commit(frame, step)
        return self._record(step, frame, deskew_ms)

    def _accept(self, scan: Scan, track: _Track, deskew_ms: float) -> OdometryStep:
        """A verified tracking step: the motion composed onto the last verified pose,
        published at the stamps."""
        E, E_inv = self.extrinsic, self._extrinsic_inv
        target = track.target
        T, again_ms = self._second_pass(scan, track)
        cov_T = (self.relative_fallback if track.covariance is None
                 else floor_covariance(track.covariance, self.relative_floor))
        self._last_step_cov = cov_T
        pose_lidar = orthonormalize(target.pose_lidar @ T)
        pose_cov = compose_covariance(target.pose_lidar, target.pose_cov, T, cov_T)
        # what is published: poses of the sensor at the stamps (deskewed scans are
        # registered at mid-sweep)
        pub = self._at_stamp(pose_lidar, scan)
        T_pub = invert_transform(self._at_stamp(target.pose_lidar, target.scan)) @ pub
        relative = E @ T_pub @ E_inv
        dt = (scan.stamp_ns - target.stamp_ns) * 1e-9
        est = track.estimate
        step = OdometryStep(
            index=self.n_frames, stamp_ns=scan.stamp_ns, frame_id=scan.frame_id,
            pose_lidar=pub, pose=E @ pub @ E_inv,
            pose_cov=conjugate_covariance(pose_lidar, pose_cov, E, right=_to_stamp(scan)),
            twist=twist_from_relative(relative, dt), accepted=True,
            target_index=target.index, target_stamp_ns=target.stamp_ns,
            relative_lidar=T_pub, relative=relative,
            relative_cov=conjugate_covariance(T, cov_T, E,
                                              left=invert_transform(_to_stamp(target.scan)),
                                              right=_to_stamp(scan)), dt_s=dt,
            registration_ms=float(track.ms + again_ms), preprocess_ms=track.preprocess_ms,
            reanchored=track.reanchored, score=track.score, estimate=est,
            info=getattr(est, "extra", None) if getattr(est, "extra", None) is not None
            else est)
        frame = Frame(self.n_frames, scan, pose_lidar, pose_cov, True, target.index, cov_T)
        step.map_ms = self._commit(frame, step)
        self._observe_heading(T, step)
        return self._record(step, frame, deskew_ms)

    def outage_s(self, stamp_ns: int) -> float:
        """Seconds from the last verified scan to ``stamp_ns`` (0 before any)."""
        if self.last_verified_ns is None:
            return 0.0
        return max(0.0, (int(stamp_ns) - self.last_verified_ns) * 1e-9)

    def _reject(self, scan: Scan, track: _Track, deskew_ms: float) -> OdometryStep:
        """A scan tracking could not verify: the pose predicted from the last verified scan,
        its covariance inflated and growing with the outage (see the class docstring); the
        scan becomes the candidate anchor."""
        E, E_inv = self.extrinsic, self._extrinsic_inv
        last = self._last
        t = max(0.0, (scan.stamp_ns - last.stamp_ns) * 1e-9)
        horizon = self.max_prior_gap_ns * 1e-9
        xi = self.velocity(last.stamp_ns)     # the last velocity (None: unknown)
        unknown = xi is None
        if unknown:
            xi = np.zeros(6)
        # extrapolated up to the horizon, then held: never back towards the last verified pose
        pose_lidar = orthonormalize(last.pose_lidar @ se3_exp(xi * min(t, horizon)))
        pub = self._at_stamp(pose_lidar, scan)
        # inflated from the last VERIFIED pose (consecutive rejects do not compound): the
        # last pose covariance and step covariance times reject_inflation, once, then floored;
        # then the outage's growth (see the class docstring), isotropic per block. In the base
        # frame at the last verified pose, so that the mount's lever arm does not turn with
        # the predicted yaw; never below the outage's previous message (PSD order)
        acc, ang = self.outage_accel
        held = max(0.0, t - horizon)
        var_p = (0.5 * acc * t * t) ** 2 + (np.linalg.norm(xi[:3]) * held) ** 2
        var_r = (0.5 * ang * t * t) ** 2 + (np.linalg.norm(xi[3:]) * held) ** 2
        u_p, u_r = self.unknown_speed if unknown else (0.0, 0.0)
        var_p += (u_p * t) ** 2
        var_r += (u_r * t) ** 2
        growth = np.diag([var_p] * 3 + [var_r] * 3)
        lidar_cov = floor_covariance(self.reject_inflation * (last.pose_cov + self._last_step_cov),
                                     self.reject_covariance)
        pose_cov = floor_covariance(conjugate_covariance(last.pose_lidar, lidar_cov, E),
                                    self.reject_covariance) + growth
        if self._outage_cov is not None:
            pose_cov = covariance_upper_bound(self._outage_cov, pose_cov)
        self._outage_cov = pose_cov
        lidar_cov = lidar_cov + growth
        v = self._last_twist
        twist = v.copy() if held == 0.0 else np.zeros(6)
        vv = float(v[:3] @ v[:3]) if held > 0.0 else 0.0
        ww = float(v[3:] @ v[3:]) if held > 0.0 else 0.0
        twist_cov = np.diag([(acc * t) ** 2 + vv + u_p ** 2] * 3
                            + [(ang * t) ** 2 + ww + u_r ** 2] * 3)
        est = track.estimate
        step = OdometryStep(
            index=self.n_frames, stamp_ns=scan.stamp_ns, frame_id=scan.frame_id,
            pose_lidar=pub, pose=E @ pub @ E_inv, pose_cov=pose_cov, twist=twist,
            accepted=False, reason=track.reason or "rejected", target_index=last.index,
            target_stamp_ns=last.stamp_ns, dt_s=t, registration_ms=float(track.ms),
            preprocess_ms=track.preprocess_ms, outage_s=self.outage_s(scan.stamp_ns),
            twist_cov=twist_cov, score=track.score, estimate=est,
            info=getattr(est, "extra", None) if getattr(est, "extra", None) is not None
            else est)
        frame = Frame(self.n_frames, scan, pose_lidar, lidar_cov, verified=False)
        self._anchor = frame
        self.n_rejected += 1
        return self._record(step, frame, deskew_ms)

    @staticmethod
    def _at_stamp(pose: np.ndarray, scan: Scan) -> np.ndarray:
        """A scan's registration-frame pose -> the pose of the sensor at its stamp."""
        return pose if scan.to_stamp is None else pose @ scan.to_stamp

    # ------------------------------------------------------------------ the network lane
    def apply(self, job: PairJob, estimate: PairEstimate) -> Optional[PairStep]:
        """The network lane's answer to ``job`` -> what to publish (None when the job is from
        before a reset).

        Where tracking verified both scans and at least one scan lies between them, the
        tracked chain between them (``job.prior``, its covariance floored by
        :data:`CHAIN_DRIFT`) checks the pair (issue 35):

        - a pair GICP verified is compared with it (``chain_distance``, squared Mahalanobis
          under both covariances): farther than :data:`CHAIN_GATE` it is counted in
          ``n_pairs_inconsistent`` and, with ``chain_gate`` set (the default), not published;
        - a pair GICP refused because the scans alone cannot tell it (``refine`` kinds
          overlap, degenerate, ambiguous: a straight road seen sparsely, a corridor) is fused
          with the chain, its weakest direction given :data:`WEAK_AXIS_SIGMA_M`: when the two
          agree within ``chain_gate`` it is published with the fused pose and covariance
          (``from_chain``, ``n_pairs_from_chain``), else not;
        - any other refused pair (free space, divergence) is not published.

        Without a verified chain (the source's pose a prediction), a refused pair is not
        published and a verified one is not checked. A verified pair whose source tracking
        had lost, while tracking has verified nothing newer since, re-anchors tracking at the
        source (its pose: the target's times the pair's motion).
        """
        if job.epoch != self.epoch:
            return None
        self.n_pairs += 1
        src, tgt = job.source, job.target
        verified = getattr(self.pipeline, "mode", "gicp") != "none"
        T = np.array(estimate.transform, dtype=np.float64)
        problem = check_transform(T)
        step = PairStep(tgt.index, src.index, tgt.stamp_ns, src.stamp_ns, src.frame_id,
                        accepted=bool(estimate.accepted) and not problem, verified=verified,
                        reason=problem or estimate.reason or "", estimate=estimate)
        # the chain: tracking's steps between the two scans; at one step (gap 1) it is
        # tracking's own registration of the same two scans, no second opinion of them
        chain = (verified and src.verified and job.prior_cov is not None
                 and src.index - tgt.index >= 2)
        Q = self.chain_covariance(job) if chain else None
        floor = np.diag([CHAIN_CHECK_FLOOR_M ** 2] * 3
                        + [math.radians(CHAIN_CHECK_FLOOR_DEG) ** 2] * 3)
        gate = self.chain_gate if self.chain_gate is not None else CHAIN_GATE
        if not step.accepted:
            kind = getattr(estimate, "kind", "")
            if not (chain and not problem and kind in CHAIN_SETTLES):
                step.reason = step.reason or "rejected"
                return step
            P = self._weak_axis_covariance(estimate)
            T_f, cov_f, d2 = fuse_with_chain(T, P, np.asarray(job.prior, np.float64), Q,
                                             check_floor=floor)
            step.chain_distance = d2
            if not d2 <= gate:
                step.reason = (f"{step.reason}; the tracked chain does not settle it "
                               f"(squared Mahalanobis distance {d2:.1f} > {gate:g})")
                return step
            st, sr = largest_sigmas(cov_f)
            if st > FUSED_MAX_SIGMA_M or sr > FUSED_MAX_SIGMA_DEG:
                step.reason = (f"{step.reason}; fused with the tracked chain it is still "
                               f"uncertain (sigma {st:.2f} m, {sr:.2f} deg > "
                               f"{FUSED_MAX_SIGMA_M:.2f} m, {FUSED_MAX_SIGMA_DEG:.2f} deg)")
                return step
            step.accepted, step.reason, step.from_chain = True, "", kind
            T, cov = T_f, floor_covariance(cov_f, self.relative_floor)
            self.n_pairs_from_chain += 1
        else:
            cov = (self.relative_fallback if estimate.covariance is None
                   else floor_covariance(estimate.covariance, self.relative_floor))
            if chain:
                d = pose_difference(T, job.prior)
                try:
                    step.chain_distance = float(d @ np.linalg.solve(cov + Q + floor, d))
                except np.linalg.LinAlgError:
                    step.chain_distance = float("inf")
                if not step.chain_distance <= CHAIN_GATE:
                    self.n_pairs_inconsistent += 1
                if self.chain_gate is not None and not step.chain_distance <= self.chain_gate:
                    step.accepted = False
                    step.reason = (f"disagrees with the tracked chain between the scans "
                                   f"(squared Mahalanobis distance {step.chain_distance:.1f} > "
                                   f"{self.chain_gate:g})")
                    return step
        last = self._last
        if verified and not src.verified and tgt.verified and last is not None \
                and src.index > last.index and any(f is src for f in self._recent):
            self._reanchor(src, tgt, T, cov)
            step.reanchored = True
        E, E_inv = self.extrinsic, self._extrinsic_inv
        # the mid-sweep motion moved to the two scans' stamps, and its covariance with it
        left, right = invert_transform(_to_stamp(tgt.scan)), _to_stamp(src.scan)
        T_pub = left @ T @ right
        step.relative_lidar = T_pub
        step.relative = E @ T_pub @ E_inv
        step.relative_cov = conjugate_covariance(T, cov, E, left=left, right=right)
        dt = step.dt_s
        if dt > 0 and verified:
            self._pair_velocity = (se3_log(T) / dt, src.stamp_ns)
        self.n_pairs_accepted += 1
        return step

    def chain_covariance(self, job: PairJob) -> np.ndarray:
        """(6, 6) the covariance of ``job.prior`` (the tracked chain between the pair's scans)
        for checking the pair: the chain's own, floored by :data:`CHAIN_DRIFT` and
        :data:`CHAIN_DRIFT_DEG_PER_M` times the path length between the two scans."""
        L = self.path_length(job.target, job.source)
        st = CHAIN_DRIFT * L
        sr = math.radians(CHAIN_DRIFT_DEG_PER_M) * L
        return floor_covariance(np.asarray(job.prior_cov, dtype=np.float64),
                                (st * st,) * 3 + (sr * sr,) * 3)

    def path_length(self, a: Frame, b: Frame) -> float:
        """Metres tracked from frame ``a`` to the later frame ``b`` (the straight distance
        where the frames between them are no longer held)."""
        frames = [f for f in self._recent if a.index <= f.index <= b.index]
        if not frames or frames[0] is not a or frames[-1] is not b:
            frames = [a, b]
        pos = np.array([f.pose_lidar[:3, 3] for f in frames])
        return float(np.linalg.norm(np.diff(pos, axis=0), axis=1).sum())

    def _weak_axis_covariance(self, estimate: Any) -> np.ndarray:
        """(6, 6) a refused pair's covariance for the fusion with the chain: the Hessian's
        (or the fallback where it is singular), floored, plus WEAK_AXIS_SIGMA_M^2 along its
        weakest translation direction (all three where that direction is unknown)."""
        cov = getattr(estimate, "refused_covariance", None)
        P = (self.relative_fallback.copy() if cov is None
             else floor_covariance(np.asarray(cov, dtype=np.float64), self.relative_floor))
        w = getattr(estimate, "weak_axis", None)
        W = (np.eye(3) if w is None else np.outer(w, w) / max(float(np.dot(w, w)), 1e-12))
        P[:3, :3] += WEAK_AXIS_SIGMA_M ** 2 * W
        return P

    def _reanchor(self, src: Frame, tgt: Frame, T: np.ndarray, cov: np.ndarray) -> None:
        """Tracking resumes from ``src`` at the pose the verified pair gives it."""
        src.pose_lidar = orthonormalize(tgt.pose_lidar @ T)
        src.pose_cov = compose_covariance(tgt.pose_lidar, tgt.pose_cov, T, cov)
        src.verified, src.tracked_from, src.step_cov = True, tgt.index, cov
        self._history.clear()
        self._history.extend([tgt, src])        # the velocity: the pair's average
        self._outage_cov = None
        self.buffer.push(src)
        self.map.insert(src.scan, src.pose_lidar)
        self._anchor = None
        self.last_verified_ns = src.stamp_ns
        self._last_step_cov = cov
        self.n_pairs_reanchored += 1

    # ------------------------------------------------------------------ state changes
    def _commit(self, frame: Frame, step: OdometryStep) -> float:
        """A verified scan: tracked, the outage over, into the local map -> ms of the map
        insertion."""
        self.buffer.push(frame)
        self._history.append(frame)
        self._anchor = None
        self._outage_cov = None
        self.last_verified_ns = frame.stamp_ns
        self._last_twist = step.twist
        t0 = time.perf_counter()
        self.map.insert(frame.scan, frame.pose_lidar)
        return (time.perf_counter() - t0) * 1e3 if self.map.enabled else 0.0

    def _record(self, step: OdometryStep, frame: Frame, deskew_ms: float) -> OdometryStep:
        """The odometry's state after this scan: its stamp and frame id, the frame held and
        the step published."""
        step.deskew_ms = deskew_ms
        self._recent.append(frame)
        self.n_frames += 1
        self.last_stamp_ns = step.stamp_ns
        self.frame_id = step.frame_id
        self.pose_lidar = frame.pose_lidar if frame.verified else self.pose_lidar
        self.pose_cov = frame.pose_cov if frame.verified else self.pose_cov
        self.last_step = step
        return step


def weak_direction_covariance(cov: np.ndarray, T: np.ndarray, cand: Any) -> np.ndarray:
    """A verified tracking step's covariance (6, 6, target frame) with
    (TRACK_WEAK_SIGMA_PER_M x |t|)^2 added along its weakest translation direction when the
    verifier found that direction weakly constrained (``cand.constraint_share`` under
    :data:`TRACK_WEAK_SHARE`; ``cand.weakest`` in the source frame, turned by T (4, 4) into
    the target's); unchanged otherwise."""
    w = getattr(cand, "weakest", None)
    share = float(getattr(cand, "constraint_share", 1.0))
    if w is None or not share < TRACK_WEAK_SHARE:
        return cov
    u = np.asarray(T, dtype=np.float64)[:3, :3] @ np.asarray(w, dtype=np.float64)
    u = u / max(float(np.linalg.norm(u)), 1e-12)
    sigma = TRACK_WEAK_SIGMA_PER_M * float(np.linalg.norm(np.asarray(T)[:3, 3]))
    out = np.array(cov, dtype=np.float64)
    out[:3, :3] += sigma * sigma * np.outer(u, u)
    return out


def fuse_with_chain(T: np.ndarray, P: np.ndarray, C: np.ndarray, Q: np.ndarray,
                    check_floor: Optional[np.ndarray] = None
                    ) -> Tuple[np.ndarray, np.ndarray, float]:
    """Fuse a pair estimate T (4, 4; covariance P (6, 6)) with the tracked chain C (4, 4;
    covariance Q), both T_ts with perturbations in the target frame (``geometry.perturb``)
    -> (the fused T_ts, its covariance (P^-1 + Q^-1)^-1, the squared Mahalanobis distance
    d^T (P + Q + check_floor)^-1 d of d = T - C). Linearised at C (the two are close when
    they agree)."""
    d = pose_difference(T, C)
    try:
        Pi, Qi = np.linalg.inv(P), np.linalg.inv(Q)
        cov = np.linalg.inv(Pi + Qi)
        d2 = float(d @ np.linalg.solve(P + Q + (0.0 if check_floor is None else check_floor),
                                       d))
    except np.linalg.LinAlgError:
        return T, P, float("inf")
    cov = 0.5 * (cov + cov.T)
    return orthonormalize(perturb(C, cov @ Pi @ d)), cov, d2


def _to_stamp(scan: Scan) -> np.ndarray:
    return np.eye(4) if scan.to_stamp is None else scan.to_stamp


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
    scan.revision += 1
    return True
