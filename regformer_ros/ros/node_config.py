"""The node's configuration, typed: ``PARAMETERS`` (every ROS parameter, its default and its
meaning: the one place that documents them, mirrored by the README table) and ``NodeConfig``
(the validated values, built in one place, ``NodeConfig.from_parameters``).

ROS-free: the node declares ``PARAMETERS``, reads their values and hands them over; every
check and conversion (lists to matrices, choices, ranges) happens here and raises
``ConfigError`` with a one-line reason.
"""
from __future__ import annotations

import math
import os
from dataclasses import dataclass
from typing import Any, Dict, List, Mapping, Sequence, Tuple

import numpy as np

from ..geometry import extrinsic_matrix
from ..odometry.odometry import DEFAULT_RELATIVE_FALLBACK, DEFAULT_RELATIVE_FLOOR
from ..odometry.lanes import NETWORK_MODES
from ..registration.pipeline import ODOMETRY_MODES
from ..registration.refine import REFINE_MODES, RefineConfig

#: on_reject's choices (the first is the default)
ON_REJECT = ("separate", "inflate", "skip")

#: name -> (default, meaning). The single list of the node's parameters (README table source).
PARAMETERS: Dict[str, Tuple[Any, str]] = {
    "weights": ("default", "weight file path; 'default' = the shipped weights (an untrained "
                           "network with a warning if that file is missing); 'untrained' = a "
                           "seeded untrained network (tests, benchmarks)"),
    "device": ("cpu", "torch device: cpu, cuda, cuda:N or auto"),
    "sensor": ("auto", "the LiDAR: auto = detect it from the first clouds (ring field, "
                       "organised rows, scan-line order or elevation histogram; logged), "
                       "weights = the geometry stored with the weights, or a preset: vlp16, "
                       "vlp32c, hdl32e, hdl64e (kitti), os0-64, os0-128, os1-64, os1-128, "
                       "os2-64, os2-128, pandar64, pandar128, pandarxt32, nuscenes, ouster64"),
    "sensor_rows": (0, "channels; 0 = from the preset or detection"),
    "sensor_fov": ([0.0, 0.0], "elevation of the top and bottom channel, degrees; [0, 0] = "
                               "from the preset or detection"),
    "sensor_columns": (0, "firings per revolution; 0 = from the preset or detection"),
    "min_points": (100, "scans with fewer finite, non-zero points are skipped"),
    "gap": (1, "the network lane pairs each scan with the scan this many verified scans "
               "before it (10 = the paper's protocol; the first scans pair with the first "
               "scan); odometry is tracked on every scan whatever the gap"),
    "odom_frame": ("odom", "header.frame_id of odometry, path and TF (REP-105)"),
    "base_frame": ("base_link", "child_frame_id of odometry and TF; '' = report the LiDAR "
                                "frame itself (extrinsic must then be identity)"),
    "lidar_frame": ("", "frame id of the clouds; '' = take each cloud's header.frame_id (a "
                        "change is rejected); set = override whatever the header says"),
    "extrinsic_translation": ([0.0, 0.0, 0.0], "LiDAR origin in the base frame, x y z metres"),
    "extrinsic_rotation": ([0.0, 0.0, 0.0], "LiDAR orientation in the base frame: 3 values "
                                            "roll pitch yaw (rad) or 4 values quaternion "
                                            "x y z w"),
    "extrinsic_from_tf": (True, "where tf2_ros is installed, look the LiDAR mount up in TF "
                                "(base_frame <- the clouds' frame, e.g. from a "
                                "robot_state_publisher's /tf_static) before the first scan, and "
                                "use it instead of extrinsic_*; without tf2_ros, or when TF has "
                                "none within tf_timeout, the parameters stay (logged)"),
    "tf_timeout": (2.0, "seconds to wait for the LiDAR mount in TF at the first scan (with "
                   "no extrinsic_* the node then runs on the identity mount, WARNs and "
                   "keeps looking; a late mount restarts the odometry in the base frame)"),
    "backend": ("auto", "how the network runs: auto = the compiled network (AOTInductor) if "
                        "`regformer compile` built one for these weights, sensor and device, "
                        "else eager PyTorch; aoti = build it at start if missing (about 4 "
                        "minutes on a fresh 2-core machine, once); eager = plain PyTorch"),
    "compiled_dir": ("", "cache folder of compiled networks; '' = $REGFORMER_CACHE or "
                         "~/.cache/regformer_ros"),
    "refine": ("gicp", "gicp: the network proposes, GICP refines and verifies each gap pair; "
                       "none: publish the network's estimate unverified (the network then "
                       "registers every scan for the odometry too, in the tracking lane)"),
    "network": ("realtime", "the network lane (RegFormer + GICP on the gap pairs): realtime = "
                            "in its own process beside the tracking lane, on the newest gap "
                            "pair whenever it is free (odometry never waits for it); "
                            "every_pair = every gap pair, in order, before the next scan "
                            "(deterministic; the odometry waits); off = tracking alone, no "
                            "relative poses"),
    "network_nice": (10, "niceness added to the network lane's process (realtime): when the "
                         "CPU is short, tracking keeps its rate and the lane's share falls"),
    "network_backoff": (0.0, "seconds: with network realtime, gap pairs are withheld from the "
                             "network lane for this long after the tracking lane fell behind (a "
                             "scan dropped, or one that waited over half a period), so that "
                             "the lane's process leaves the CPU to tracking; 0 = never (the "
                             "default: 1 s cost half the network poses for no measured gain "
                             "in odometry, docs/pipeline/lanes.md)"),
    "network_duty": (0.0, "with network realtime: the share of the time the network lane may "
                          "work, in (0, 1]: after a pair that took t it waits t (1 / duty - 1) "
                          "before the next (1 = at once); 0 = auto: 0.5 on a CPU (the lane's "
                          "process shares the cores with tracking: at full duty it cost "
                          "tracking 3-8 of 50 real scans against 2-3 at 0.5, "
                          "docs/pipeline/lanes.md), 1 on a GPU"),
    "network_cpus": ([-1], "CPUs the network lane's process (realtime) may run on: [] = any; "
                           "negative numbers count from the last (-1: the last CPU)"),
    "heading": ("auto", "the driving direction in the LiDAR frame, which the network's input is "
                        "turned by (its weights learnt a forward-looking LiDAR): auto measures "
                        "it from straight verified motion (decided after 2 m, revised while "
                        "the evidence changes, measured again after a reset; a LiDAR within 20 "
                        "deg of forward is left as it is; 0 when the mount is known from TF or "
                        "extrinsic_*); off; or degrees about z, e.g. 124"),
    "odometry_mode": ("local_map", "how the tracking lane registers each scan: local_map = "
                                   "against a local map of recent verified scans (VGICP, "
                                   "1 m voxels); pairs = against the previous verified scan "
                                   "(GICP coarse to fine)"),
    "fine_voxel": (RefineConfig.fine_voxel, "GICP fine-stage voxel size, metres"),
    "refine_max_range": (RefineConfig.max_range, "GICP uses points within this horizontal "
                                                 "range, metres"),
    "refine_threads": (1, "small_gicp threads of the network lane's pair GICP"),
    "tracking_threads": (1, "small_gicp threads of the tracking lane (preprocessing, map "
                            "alignment, verification)"),
    "min_structure_inliers": (RefineConfig.min_structure_inliers,
                              "verification: reject a pair when fewer of the source's structure "
                              "points (walls, poles: not ground) lie within inlier_distance of "
                              "the target"),
    "inlier_distance": (RefineConfig.inlier_distance, "verification inlier distance, metres"),
    "inlier_ring_share": (RefineConfig.inlier_ring_share,
                          "verification: on sparse sensors the inlier distance of a point grows "
                          "to this share of the target scan's channel gap at its range (range x "
                          "the measured elevation step between channels; a VLP-16 at 35 m: "
                          "0.6 m); 0 = inlier_distance everywhere"),
    "tilt_floor_share": (RefineConfig.tilt_floor_share,
                         "covariance: the roll and pitch sigma of a pair is at least this share "
                         "of the scans' measured channel spacing (sparse sensors: a VLP-16 "
                         "0.1 deg); 0 = the Hessian's own"),
    "max_sigma_m": (RefineConfig.max_sigma_m, "verification: reject a degenerate pair whose "
                                              "translation sigma exceeds this, metres"),
    "max_sigma_deg": (RefineConfig.max_sigma_deg, "verification: reject a degenerate pair "
                                                  "whose rotation sigma exceeds this, degrees"),
    "on_reject": ("separate", "odometry of a scan tracking could not verify (the "
                              "constant-velocity prediction, its covariance >= 100x the last "
                              "one and growing with the time since the last verified scan): "
                              "separate = on regformer/odometry_predicted only, so that "
                              "regformer/odometry carries measurements alone (what a fusion "
                              "filter takes); inflate = on regformer/odometry too; skip = "
                              "nowhere"),
    "max_outage": (1.0, "seconds: once no scan has verified for longer, odometry is not "
                        "published at all (whatever on_reject says) and the diagnostics "
                        "report ERROR, until a scan verifies again"),
    "max_free_space": (RefineConfig.max_free_space,
                       "verification: reject a pair when more than this fraction of the "
                       "source's structure lies where the target scan saw through (free "
                       "space; 1 = off)"),
    "free_space_trim_sectors": (RefineConfig.free_space_trim_sectors,
                                "verification: the free-space fraction leaves out this many of "
                                "its 36 azimuth sectors (10 deg), those with the most points in "
                                "free space (traffic that moved between the scans); 0 = all"),
    "max_slide_gain": (RefineConfig.max_slide_gain,
                       "verification: where the weakest direction is weakly constrained, reject "
                       "a pair whose pose, slid 0.75-5 m along it, scores more than this higher "
                       "(ambiguous, as in a street canyon; 1 = off)"),
    "min_constraint_share": (RefineConfig.min_constraint_share,
                             "verification: reject a degenerate pair when a smaller share of "
                             "the inlier surface faces the weakest direction (a corridor: "
                             "0.0007)"),
    "area_waiver_share": (RefineConfig.area_waiver_share,
                          "verification: the 20 m^2 degeneracy area bound is waived where at "
                          "least this share of the inlier surface faces the weakest direction "
                          "(sparse sensors sample less area)"),
    "pose_covariance_diagonal": ([1e-6, 1e-6, 1e-6, 1e-8, 1e-8, 1e-8],
                                 "floor of the odometry pose covariance diagonal (x y z rotX "
                                 "rotY rotZ); the covariance itself accumulates the pairs'"),
    "twist_covariance_diagonal": ([1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6],
                                  "floor of the odometry twist covariance diagonal"),
    "relative_covariance_diagonal": (list(DEFAULT_RELATIVE_FALLBACK),
                                     "relative pose covariance diagonal where the registration "
                                     "gives none (refine none)"),
    "relative_covariance_floor": (list(DEFAULT_RELATIVE_FLOOR),
                                  "floor of the relative pose covariance diagonal (GICP's "
                                  "Hessian covariance can be optimistic)"),
    "on_time_jump": ("reset", "a cloud stamped more than time_jump_threshold s BEFORE the last "
                              "one (a bag that loops or restarts): reset = reset the odometry "
                              "and start over from it; reject = skip it (and every cloud until "
                              "the stamps pass the last one again)"),
    "time_jump_threshold": (1.0, "seconds: a smaller backward step or a duplicate stamp is "
                                 "always skipped"),
    "on_frame_change": ("reject", "a cloud whose frame id differs from the stream's: reject = "
                                  "skip it until the reset service is called; reset = reset "
                                  "the odometry and start over in the new frame"),
    "deskew": (True, "motion-compensate clouds that carry per-point times (Velodyne time, "
                     "Ouster t, Hesai timestamp, Livox offset_time) with the last motion, to "
                     "mid-sweep, before registration; clouds without times are untouched"),
    "deskew_passes": (1, "1: deskew with the predicted velocity only; 2: again with the "
                         "scan's own tracked motion, aligned once more (a second GICP "
                         "preprocessing per scan; for rolling-shutter scans at speed)"),
    "max_prior_gap": (1.0, "seconds: after a larger gap in the stream the constant-velocity "
                           "prediction is not used (the motion since is unknown): tracking "
                           "starts from the last pose, and a network pair re-anchors it if "
                           "that fails"),
    "publish_tf": (True, "broadcast odom -> base on /tf (needs tf2_ros; off with a log line "
                         "where it is not installed)"),
    "qos_reliability": ("best_effort", "input QoS: best_effort (sensor data) or reliable "
                                       "(bag replays of big clouds)"),
    "qos_depth": (5, "input QoS history depth"),
    "queue_size": (1, "scans waiting for the tracking lane; when full the oldest is dropped "
                      "(latest wins)"),
    "path_max_poses": (5000, "poses kept in regformer/path (oldest trimmed)"),
    "path_interval": (1.0, "publish regformer/path at most once per this many seconds of scan "
                           "time (a long Path costs ms to send); 0 = after every scan"),
    "stats_interval": (5.0, "seconds between latency/drop log lines and diagnostics (wall "
                            "clock; 0 = off)"),
    "warn_throttle": (2.0, "seconds between repeated warnings of one kind"),
    "torch_threads": (1, "torch intra-op threads of the network lane; 0 = torch's default"),
}


#: The parameters ``ros2 param set`` changes while the node runs (applied from the next scan:
#: verification thresholds, covariances, what to do on rejections, stamps and frames, path
#: and log pacing). Every other parameter is read-only: set at start, refused afterwards.
LIVE_PARAMETERS: Tuple[str, ...] = (
    "min_structure_inliers", "inlier_distance", "inlier_ring_share", "tilt_floor_share",
    "max_sigma_m", "max_sigma_deg", "max_free_space", "free_space_trim_sectors",
    "max_slide_gain", "min_constraint_share", "area_waiver_share",
    "on_reject", "max_outage", "pose_covariance_diagonal", "twist_covariance_diagonal",
    "relative_covariance_diagonal", "relative_covariance_floor", "on_time_jump",
    "time_jump_threshold", "on_frame_change", "path_max_poses", "path_interval",
    "warn_throttle", "heading",
)


class ConfigError(ValueError):
    """A parameter value is unusable: the node logs one line and exits non-zero."""


def _as_float_list(name: str, value: Any, lengths: Sequence[int]) -> List[float]:
    try:
        out = [float(v) for v in value]
    except (TypeError, ValueError):
        raise ConfigError(f"parameter {name} must be a list of numbers, got {value!r}") from None
    if len(out) not in lengths:
        want = " or ".join(str(n) for n in lengths)
        raise ConfigError(f"parameter {name} needs {want} values, got {len(out)}")
    if not all(math.isfinite(v) for v in out):
        raise ConfigError(f"parameter {name} has non-finite values: {out}")
    return out


def _diag6(name: str, value: Any) -> List[float]:
    from ..geometry import covariance_diagonal

    try:
        return covariance_diagonal(f"parameter {name}", _as_float_list(name, value, (6,))).tolist()
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


@dataclass(frozen=True)
class NodeConfig:
    """The node's validated parameters (see ``PARAMETERS`` for each one's meaning)."""

    weights: str
    device: str
    sensor: str
    sensor_rows: int
    sensor_fov: Tuple[float, ...]    # () or (up, down) degrees
    sensor_columns: int
    sensor_geometry: Any    # SensorConfig of a preset / explicit geometry, None = auto / weights
    min_points: int
    gap: int
    odom_frame: str
    base_frame: str
    lidar_frame: str
    extrinsic: np.ndarray    # (4, 4) LiDAR -> base, from extrinsic_translation / _rotation
    extrinsic_from_tf: bool
    tf_timeout: float
    pose_cov: List[float]    # pose_covariance_diagonal
    twist_cov: List[float]    # twist_covariance_diagonal
    relative_cov: List[float]    # relative_covariance_diagonal
    relative_floor: List[float]    # relative_covariance_floor
    refine: str
    backend: str
    compiled_dir: str
    on_time_jump: str
    on_frame_change: str
    time_jump_threshold: float
    deskew: bool
    deskew_passes: int
    max_prior_gap: float
    odometry_mode: str
    network: str
    network_nice: int
    network_backoff: float
    network_duty: float
    network_cpus: Tuple[int, ...]    # resolved against os.cpu_count() at start
    heading: Any              # "auto", "off" or degrees (odometry.heading.parse_heading)
    on_reject: str
    max_outage: float
    refine_config: RefineConfig    # fine_voxel, refine_max_range, refine_threads, min_structure_inliers, inlier_distance, inlier_ring_share, tilt_floor_share, max_sigma_m, max_sigma_deg, max_free_space, free_space_trim_sectors, max_slide_gain, min_constraint_share, area_waiver_share
    publish_tf: bool
    qos_reliability: str
    qos_depth: int
    queue_size: int
    path_max_poses: int
    path_interval: float
    stats_interval: float
    warn_throttle: float
    torch_threads: int
    tracking_threads: int

    @classmethod
    def from_parameters(cls, g: Mapping[str, Any]) -> "NodeConfig":
        """Parameter values by name (every name of ``PARAMETERS``) -> NodeConfig, checked
        group by group (the network and sensor, frames, covariances, the stream's policies,
        refinement, transport).

        Raises:
            ConfigError: a value is unusable (one line naming the parameter).
        """
        v = _Values(g)
        return cls(**_network_fields(v), **_frame_fields(v), **_covariance_fields(v),
                   **_stream_fields(v), **_refine_fields(v), **_transport_fields(v))


class _Values:
    """The parameter values by name, read as checked types (ConfigError naming the
    parameter otherwise)."""

    def __init__(self, g: Mapping[str, Any]):
        missing = [n for n in PARAMETERS if n not in g]
        if missing:
            raise ConfigError(f"parameters missing: {', '.join(missing)}")
        self.g = g

    def integer(self, name: str, lo: int) -> int:
        v = self.g[name]
        if isinstance(v, bool) or not isinstance(v, int) or v < lo:
            raise ConfigError(f"parameter {name} must be an integer >= {lo}, got {v!r}")
        return int(v)

    def number(self, name: str, lo: float) -> float:
        v = self.g[name]
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                or v < lo:
            raise ConfigError(f"parameter {name} must be a number >= {lo}, got {v!r}")
        return float(v)

    def text(self, name: str) -> str:
        v = self.g[name]
        if not isinstance(v, str):
            raise ConfigError(f"parameter {name} must be a string, got {v!r}")
        return v.strip()

    def choice(self, name: str, choices: Sequence[str], listing: str = "") -> str:
        raw = self.g[name]
        if isinstance(raw, bool) and "off" in choices:
            # ROS parses `-p network:=off` as YAML 1.1's boolean false
            v = "off" if not raw else "on"
        else:
            v = self.text(name).lower()
        if v not in choices:
            raise ConfigError(f"parameter {name} must be {listing or ' or '.join(choices)}, "
                              f"got {self.g[name]!r}")
        return v

    def flag(self, name: str) -> bool:
        v = self.g[name]
        if not isinstance(v, bool):
            raise ConfigError(f"parameter {name} must be true or false, got {v!r}")
        return v

    def floats(self, name: str, lengths: Sequence[int]) -> List[float]:
        return _as_float_list(name, self.g[name], lengths)

    def diag6(self, name: str) -> List[float]:
        return _diag6(name, self.g[name])


def _network_fields(v: _Values) -> Dict[str, Any]:
    """weights, device, backend and the sensor the network sees."""
    from ..registration.compiled import BACKENDS
    from ..sensors import sensor_from_options

    p: Dict[str, Any] = {"weights": v.text("weights") or "default",
                         "device": v.text("device") or "cpu",
                         "sensor": v.text("sensor").lower() or "auto",
                         "sensor_rows": v.integer("sensor_rows", 0)}
    fov = v.floats("sensor_fov", (2,))
    p["sensor_fov"] = () if fov == [0.0, 0.0] else tuple(fov)
    p["sensor_columns"] = v.integer("sensor_columns", 0)
    try:
        p["sensor_geometry"] = sensor_from_options(p["sensor"], p["sensor_rows"],
                                                   p["sensor_fov"], p["sensor_columns"])
    except ValueError as exc:
        raise ConfigError(f"parameter sensor: {exc}") from None
    p["min_points"] = v.integer("min_points", 1)
    p["backend"] = v.choice("backend", BACKENDS, f"one of {', '.join(BACKENDS)}")
    p["compiled_dir"] = v.text("compiled_dir")
    p["torch_threads"] = v.integer("torch_threads", 0)
    p["tracking_threads"] = v.integer("tracking_threads", 1)
    return p


def _frame_fields(v: _Values) -> Dict[str, Any]:
    """The odom, base and LiDAR frames and the extrinsic between them."""
    p: Dict[str, Any] = {"odom_frame": v.text("odom_frame")}
    if not p["odom_frame"]:
        raise ConfigError("parameter odom_frame must not be empty")
    p["base_frame"] = v.text("base_frame")
    p["lidar_frame"] = v.text("lidar_frame")
    t = v.floats("extrinsic_translation", (3,))
    r = v.floats("extrinsic_rotation", (3, 4))
    try:
        p["extrinsic"] = extrinsic_matrix(t, r)
    except ValueError as exc:
        raise ConfigError(f"extrinsic: {exc}") from None
    p["extrinsic_from_tf"] = v.flag("extrinsic_from_tf")
    p["tf_timeout"] = v.number("tf_timeout", 0.0)
    if not p["base_frame"] and not np.allclose(p["extrinsic"], np.eye(4)):
        raise ConfigError("base_frame is empty (odometry of the LiDAR frame itself) but an "
                          "extrinsic is set: set base_frame or leave the extrinsic identity")
    if p["base_frame"] and p["base_frame"] == p["odom_frame"]:
        raise ConfigError(f"base_frame and odom_frame are both {p['odom_frame']!r}")
    return p


def _covariance_fields(v: _Values) -> Dict[str, Any]:
    return {"pose_cov": v.diag6("pose_covariance_diagonal"),
            "twist_cov": v.diag6("twist_covariance_diagonal"),
            "relative_cov": v.diag6("relative_covariance_diagonal"),
            "relative_floor": v.diag6("relative_covariance_floor")}


def _heading(v: _Values) -> Any:
    """auto, off or degrees: ``-p heading:=124`` arrives as an integer and ``heading:=off`` as
    YAML 1.1's boolean false; both mean what they say."""
    from ..odometry.heading import parse_heading
    raw = v.g["heading"]
    if isinstance(raw, bool):
        raw = "off" if not raw else "true"       # true is no heading: refused below
    elif not isinstance(raw, (int, float)):
        raw = v.text("heading")
    try:
        return parse_heading(raw)
    except ValueError as exc:
        raise ConfigError(f"parameter {exc}") from None


def _stream_fields(v: _Values) -> Dict[str, Any]:
    """Pairing, stamps, deskew, odometry mode, the network lane, rejects and outages."""
    p: Dict[str, Any] = {"gap": v.integer("gap", 1),
                         "on_time_jump": v.choice("on_time_jump", ("reset", "reject")),
                         "on_frame_change": v.choice("on_frame_change", ("reset", "reject")),
                         "time_jump_threshold": v.number("time_jump_threshold", 0.0),
                         "deskew": v.flag("deskew"),
                         "deskew_passes": v.integer("deskew_passes", 1)}
    if p["deskew_passes"] > 2:
        raise ConfigError(f"parameter deskew_passes must be 1 or 2, got "
                          f"{v.g['deskew_passes']!r}")
    p.update(max_prior_gap=v.number("max_prior_gap", 0.0),
             odometry_mode=v.choice("odometry_mode", ODOMETRY_MODES),
             network=v.choice("network", NETWORK_MODES, f"one of {', '.join(NETWORK_MODES)}"),
             network_nice=v.integer("network_nice", 0),
             network_backoff=v.number("network_backoff", 0.0),
             network_duty=v.number("network_duty", 0.0),
             heading=_heading(v),
             on_reject=v.choice("on_reject", ON_REJECT),
             max_outage=v.number("max_outage", 0.0))
    cpus = v.g["network_cpus"]
    try:
        cpus = [int(c) for c in cpus if float(c) == int(c)] if len(cpus) else []
    except (TypeError, ValueError):
        raise ConfigError(f"parameter network_cpus must be a list of integers, got "
                          f"{v.g['network_cpus']!r}") from None
    n = os.cpu_count() or 1
    if any(not -n <= c < n for c in cpus):
        raise ConfigError(f"parameter network_cpus: this machine has CPUs 0-{n - 1}, got {cpus}")
    p["network_cpus"] = tuple(sorted({c % n for c in cpus}))
    if not 0.0 <= p["network_duty"] <= 1.0:
        raise ConfigError(f"parameter network_duty must be in (0, 1] or 0 (auto), got "
                          f"{v.g['network_duty']!r}")
    if p["network_nice"] > 19:
        raise ConfigError(f"parameter network_nice must be an integer in 0-19, got "
                          f"{v.g['network_nice']!r}")
    return p


def _refine_fields(v: _Values) -> Dict[str, Any]:
    """refine and the RefineConfig of the geometric stage."""
    p: Dict[str, Any] = {"refine": v.choice("refine", REFINE_MODES,
                                            f"one of {', '.join(REFINE_MODES)}")}
    try:
        p["refine_config"] = RefineConfig(
            fine_voxel=v.number("fine_voxel", 0.0), max_range=v.number("refine_max_range", 0.0),
            threads=v.integer("refine_threads", 1),
            min_structure_inliers=v.number("min_structure_inliers", 0.0),
            inlier_distance=v.number("inlier_distance", 0.0),
            inlier_ring_share=v.number("inlier_ring_share", 0.0),
            tilt_floor_share=v.number("tilt_floor_share", 0.0),
            max_sigma_m=v.number("max_sigma_m", 0.0),
            max_sigma_deg=v.number("max_sigma_deg", 0.0),
            max_free_space=v.number("max_free_space", 0.0),
            free_space_trim_sectors=v.integer("free_space_trim_sectors", 0),
            max_slide_gain=v.number("max_slide_gain", 0.0),
            min_constraint_share=v.number("min_constraint_share", 0.0),
            area_waiver_share=v.number("area_waiver_share", 0.0))
    except ConfigError:
        raise                # a value's own type or range: it names the parameter already
    except ValueError as exc:
        raise ConfigError(f"parameter {exc}") from None    # RefineConfig's own checks
    return p


def _transport_fields(v: _Values) -> Dict[str, Any]:
    """TF, QoS, the hand-over queue, the path, statistics and log throttling."""
    p: Dict[str, Any] = {"publish_tf": v.flag("publish_tf"),
                         "qos_reliability": v.text("qos_reliability").lower().replace("-", "_")}
    if p["qos_reliability"] not in ("best_effort", "reliable"):
        raise ConfigError(f"parameter qos_reliability must be best_effort or reliable, got "
                          f"{v.g['qos_reliability']!r}")
    p.update(qos_depth=v.integer("qos_depth", 1), queue_size=v.integer("queue_size", 1),
             path_max_poses=v.integer("path_max_poses", 1),
             path_interval=v.number("path_interval", 0.0),
             stats_interval=v.number("stats_interval", 0.0),
             warn_throttle=v.number("warn_throttle", 0.0))
    return p
