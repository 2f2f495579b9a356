"""``registration_node``: RegFormer LiDAR odometry as a ROS 2 node (thin glue over the core).

    ros2 run regformer_ros registration_node --ros-args -p gap:=1 -r points:=/velodyne_points
    python -m regformer_ros.ros.node --ros-args --params-file config/registration_node.yaml

Topics and services (relative names, so namespaces and remapping work):
    sub  points                     sensor_msgs/PointCloud2 (QoS: qos_reliability, qos_depth)
    pub  regformer/relative_pose    geometry_msgs/PoseWithCovarianceStamped, one per verified
                                    gap pair of the network lane
    pub  regformer/relative_pose_scans  nav_msgs/Path of two poses: which scans a pair connects
    pub  regformer/odometry         nav_msgs/Odometry (REP-105), one per verified scan
    pub  regformer/odometry_predicted  nav_msgs/Odometry, one per scan tracking rejected: the
                                    constant-velocity prediction (``on_reject``)
    pub  regformer/path             nav_msgs/Path, the accumulated trajectory
    pub  regformer/diagnostics      diagnostic_msgs/DiagnosticArray, every stats_interval s
    pub  /tf                        odom -> base, when publish_tf and tf2_ros is importable
    srv  regformer/reset            std_srvs/Trigger: forget all scans, restart at identity

Two lanes (``docs/pipeline/lanes.md``): the tracking lane (this node's worker thread) registers
every scan against a local map from the best prediction, verifies it and publishes odometry
and TF; the network lane (``network:=realtime``: its own process, ``odometry.lane_process``)
runs RegFormer on the gap pairs (scan i against scan i - gap), GICP refines and verifies each,
and its answers come back to the worker, which publishes them as relative poses and lets a
verified pair re-anchor tracking where tracking had lost the scan. The lane takes the newest
pair whenever it is free: tracking never waits for the network. ``network:=every_pair`` runs
every pair before the next scan instead (deterministic; the odometry then waits for it).

Relative pose: ``geometry_msgs/PoseWithCovarianceStamped`` with header.frame_id = the child
(base) frame and header.stamp = the OLDER scan's stamp: the pose of the base frame at the
newer scan expressed in the base frame as it was at header.stamp (``pose_new = pose_old @
relative``), which is what a stamped pose means to tf2 (transformed into odom at its stamp it
is the newer scan's pose). Which newer scan: each relative pose is preceded by
``regformer/relative_pose_scans``, a nav_msgs/Path with the same header and two poses: [0]
stamped with the older scan (the identity: the frame the motion is expressed in), [1] stamped
with the newer scan (the relative pose). It is
chosen over TransformStamped because it carries a covariance and because both ends of the
motion are the same frame id at two times, which a TransformStamped (two different frame ids,
meant for /tf) cannot express.

Covariances (6 x 6, ROS order x y z rotX rotY rotZ): the relative pose carries the pair GICP
Hessian's covariance (``relative_covariance_floor`` as a floor; ``relative_covariance_diagonal``
when there is none, i.e. with ``refine:=none``), expressed in its header frame; the odometry
pose covariance is the tracking steps' covariances propagated along the trajectory (in the
odom frame; ``pose_covariance_diagonal`` as a floor), the twist covariance the last step's
divided by dt^2 (``twist_covariance_diagonal`` as a floor).

Rejected scans (tracking failed verification): no TF, no path entry, nothing on
``regformer/odometry`` (a fusion filter takes every message there as a measurement); the
constant-velocity prediction (held after ``max_prior_gap``: it never moves back), with a pose
covariance 100 times the last one that grows with the time since the last verified scan and
never shrinks during the outage, goes to ``regformer/odometry_predicted``
(``on_reject:=separate``, default), to both topics (``inflate``) or nowhere (``skip``);
counted in the diagnostics (``rejected_verification``), which report WARN with the reason
during the outage.
After ``max_outage`` seconds without a verified scan nothing is published and the diagnostics
report ERROR. A verified network pair, or the next scans at a candidate anchor, re-anchor
tracking (see ``odometry.Odometry``).

Threads: the subscription callback (executor thread) decodes and checks each cloud, then puts
it into a latest-wins slot (``queue_size`` scans; a full slot drops the oldest, counted); the
worker thread takes the newest scan, tracks it and publishes, and applies the network lane's
answers as they come. The reset service and the worker are serialised by a lock, so nothing
computed before a reset is published after it.

Every parameter, its default and meaning: ``node_config.PARAMETERS`` (mirrored by
``config/registration_node.yaml``; a test checks they agree).
"""
from __future__ import annotations

import os

# OpenMP threads that finish a parallel region sleep instead of spinning. torch and small_gicp
# each bring a libgomp, and each reads OMP_WAIT_POLICY once, when it is loaded: so it is set
# here, before either is imported (the user's own value wins). Spinning threads hold a core
# that the DDS reader, the decoder or another process on the robot needs; with one core busy
# elsewhere the network then ran 6-10x slower: 5 % of 10 Hz scans processed against 32 %
# passive (benchmarks/node_rate.py --input sim=sim --busy 1; docs/speed/README.md, "On real scans,
# inside the node").
OMP_WAIT_POLICY = os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import math  # noqa: E402  (after the OpenMP policy above)
import sys  # noqa: E402
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass, replace
from pathlib import Path as FilePath
from typing import Any, Dict, List, Optional, Tuple

import numpy as np

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, DurabilityPolicy
from rcl_interfaces.msg import ParameterDescriptor, SetParametersResult

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped, TransformStamped
from nav_msgs.msg import Odometry as OdometryMsg
from nav_msgs.msg import Path
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import Trigger

from ..geometry import floor_covariance
from .msgconv import (covariance_field, ns_to_sec_nanosec, set_pose, stamp_to_ns,
                      tf_of_odometry)
from .node_config import LIVE_PARAMETERS, PARAMETERS, ConfigError, NodeConfig
from ..odometry.odometry import (Odometry, OdometryStep, PairJob, PairStep, ScanRejected,
                                 frame_problem, stamp_problem)
from ..odometry.slot import Inbox
from ..odometry.stats import Stats
from ..registration.pipeline import RegistrationPipeline, Scan
from .pointcloud2 import PointCloud2Error, decode_scan

NODE_NAME = "registration_node"
TOPIC_POINTS = "points"
TOPIC_RELATIVE = "regformer/relative_pose"
TOPIC_RELATIVE_SCANS = "regformer/relative_pose_scans"
TOPIC_ODOMETRY = "regformer/odometry"
TOPIC_PREDICTED = "regformer/odometry_predicted"
TOPIC_PATH = "regformer/path"
TOPIC_DIAGNOSTICS = "regformer/diagnostics"
SERVICE_RESET = "regformer/reset"
#: network realtime: seconds the node waits at start for the network lane's process to load
#: the weights before it subscribes anyway (a compile, backend aoti, can take minutes: the
#: odometry starts without it; a bad weight file fails within this and stops the node)
LANE_START_WAIT_S = 60.0

@dataclass
class _Received:
    """A cloud as the executor thread hands it to the worker (through the latest-wins slot)."""

    scan: Scan            # admitted once: cleaned points (+ caches filled by the pipeline)
    stamp_ns: int
    frame_id: str
    stamp: Any            # the header stamp message (copied to every output)
    received: float       # time.monotonic() at arrival
    generation: int
    decode_ms: float = 0.0  # PointCloud2 -> arrays
    mount_ms: float = 0.0   # the LiDAR mount from TF (0 once resolved, or without TF)
    clean_ms: float = 0.0   # admit: finite / range checks, the stream's stamp / frame checks
    detect_ms: float = 0.0  # sensor detection (its first clouds only)

    @property
    def before_worker_ms(self) -> float:
        """Milliseconds this cloud spent in the executor thread (every stage above)."""
        return self.decode_ms + self.mount_ms + self.clean_ms + self.detect_ms


def identity_mount_text(base: str, lidar: str, waiting: bool = False) -> str:
    """What the identity mount means, in one wording for the log and the diagnostics:
    ``waiting`` while TF may still bring the mount (the odometry restarts then)."""
    if waiting:
        return (f"LiDAR mount not in TF yet ({base} <- {lidar}): the odometry of '{base}' is "
                "the LiDAR's own motion until it arrives (then it restarts); publish it on "
                "/tf_static or set extrinsic_translation / extrinsic_rotation")
    return (f"LiDAR mount unknown ({base} <- {lidar} is the identity): the odometry of "
            f"'{base}' is the LiDAR's own motion; set extrinsic_translation / "
            "extrinsic_rotation, publish the mount on /tf_static (where tf2_ros is installed), "
            "or set base_frame to '' (-p \"base_frame:=''\") to name the LiDAR frame itself")


class RegistrationNode(Node):
    """The registration node. Raises ConfigError from the constructor on bad parameters."""

    def __init__(self, tf_buffer: Any = None, **node_kwargs: Any):
        """``tf_buffer``: a tf2_ros ``Buffer`` to read the LiDAR mount from instead of the
        node's own (library use and tests; the node makes one where tf2_ros exists);
        ``node_kwargs`` go to ``rclpy.node.Node``.

        The steps: parameters, the hand-over and counters, the worker (which builds the
        tracking lane and, where it runs here, the network), the outputs, the sensor and
        mount state, then the subscription (the first cloud may come at once)."""
        super().__init__(NODE_NAME, **node_kwargs)
        self._declare_parameters()
        p = self.cfg = self._read_parameters()
        self._log = self.get_logger()
        if p.weights not in ("default", "untrained") and not FilePath(p.weights).is_file():
            raise ConfigError(f"cannot load the network: weight file not found: {p.weights}")
        self._init_handover(p)
        # The tracking lane (and, with network every_pair or refine none, the network) is
        # built and run in the worker thread only: torch run from another thread than the one
        # that loaded it measured 1.3-1.6x slower per scan (docs/speed/probes/thread_check.py).
        self._stop = threading.Event()
        self._start_worker(p)
        self._create_outputs(p)
        self._init_sensor_and_mount(p, tf_buffer)
        self._initialised.set()     # the worker may take scans now
        self.sub_points = self.create_subscription(PointCloud2, TOPIC_POINTS, self._on_cloud,
                                                   self._input_qos(p))
        self._log.info(
            f"ready: tracking {self.tracking.describe()}; network lane {self._lane_label()}; "
            f"sensor {self._sensor_label}, gap {p.gap}; subscribed to "
            f"{self.sub_points.topic_name} ({p.qos_reliability}, depth {p.qos_depth}); "
            f"odometry {p.odom_frame} -> {p.base_frame or '<lidar frame>'}; TF "
            f"{'on' if self.tf_broadcaster else 'off'}; OpenMP wait policy {OMP_WAIT_POLICY}")

    def _init_handover(self, p: NodeConfig) -> None:
        """The latest-wins slot from the executor thread to the worker, the counters, and the
        stream's bookkeeping (arrivals, stage times, the last pair, the last stamp)."""
        self.stats = Stats()
        self._slot: Inbox[_Received] = Inbox(p.queue_size)
        self._lock = threading.Lock()
        self._generation = 0
        self._arrival: "OrderedDict[int, float]" = OrderedDict()  # frame index -> arrival
        self._stages: Dict[str, float] = {}
        self._pair_stages: Dict[str, float] = {}
        self._last_pair: Optional[PairStep] = None
        self._behind_since = -math.inf     # monotonic time the tracking lane last fell behind
        self.n_pairs_withheld = 0
        self._last_enqueued_stamp: Optional[int] = None
        self._enqueued_frame: Optional[str] = None
        self._outage: Optional[Tuple[float, str]] = None   # (seconds, reason) while rejected
        self._warned_at: Dict[str, float] = {}   # kind -> monotonic time of its last warning
        self.n_resets = 0

    def _create_outputs(self, p: NodeConfig) -> None:
        """The publishers, the TF broadcaster, the reset service and the statistics timer."""
        self._path = Path()
        self._path.header.frame_id = p.odom_frame
        self._path_sent_ns: Optional[int] = None
        out_qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)
        self.pub_relative = self.create_publisher(PoseWithCovarianceStamped, TOPIC_RELATIVE,
                                                  out_qos)
        self.pub_relative_scans = self.create_publisher(Path, TOPIC_RELATIVE_SCANS, out_qos)
        self.pub_odometry = self.create_publisher(OdometryMsg, TOPIC_ODOMETRY, out_qos)
        self.pub_predicted = self.create_publisher(OdometryMsg, TOPIC_PREDICTED, out_qos)
        self.pub_path = self.create_publisher(Path, TOPIC_PATH, out_qos)
        self.pub_diag = self.create_publisher(DiagnosticArray, TOPIC_DIAGNOSTICS, out_qos)
        self.tf_broadcaster = self._make_tf_broadcaster(p.publish_tf)
        self.srv_reset = self.create_service(Trigger, SERVICE_RESET, self._on_reset)
        self._stats_timer = None
        if p.stats_interval > 0:
            # Wall (steady) clock: reports keep coming with use_sim_time and a paused /clock.
            self._stats_timer = self.create_timer(p.stats_interval, self._report_stats,
                                                  clock=Clock(clock_type=ClockType.STEADY_TIME))

    def _init_sensor_and_mount(self, p: NodeConfig, tf_buffer: Any) -> None:
        """Sensor auto: the executor thread detects it on the first good clouds, the worker
        adapts the network to it before registering the first one. The mount: the
        parameters', or TF's once it is there."""
        from ..sensors import StreamDetection

        self._detect = p.sensor == "auto" and p.sensor_geometry is None
        self._detect_vote = StreamDetection()   # sensor auto: the first clouds' detections
        self._detection: Optional[Tuple[Any, Any, int]] = None   # geometry, found, clouds
        self._sensor_applied = False
        self._sensor_label = (p.sensor if p.sensor_geometry is not None else
                              "auto (not yet detected)" if self._detect else "weights")
        self._adapted_mount = p.extrinsic[:3, :3].copy()   # the mount the network is adapted to
        self._mount = p.extrinsic                          # LiDAR -> base in use
        self._tf_buffer, self._tf_listener = (
            (tf_buffer, None) if tf_buffer is not None and p.extrinsic_from_tf and p.base_frame
            else self._make_tf_listener(p))
        self._mount_from_tf = False
        self._tf_first_cloud: Optional[float] = None
        #: tf_timeout passed with the identity mount: the node runs on (the LiDAR's own
        #: motion, WARNed) and keeps looking in TF; the odometry restarts once it arrives
        self._tf_late = False
        self._identity_warned = False

    @staticmethod
    def _input_qos(p: NodeConfig) -> QoSProfile:
        """The scans' subscription QoS: ``qos_reliability``, depth ``qos_depth``, volatile."""
        return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=p.qos_depth,
                          reliability=(ReliabilityPolicy.RELIABLE
                                       if p.qos_reliability == "reliable"
                                       else ReliabilityPolicy.BEST_EFFORT),
                          durability=DurabilityPolicy.VOLATILE)

    # ------------------------------------------------------------------------------ parameters
    def _declare_parameters(self) -> None:
        for name, (default, meaning) in PARAMETERS.items():
            live = name in LIVE_PARAMETERS
            self.declare_parameter(name, default, ParameterDescriptor(
                description=meaning + (" (live: ros2 param set applies it from the next scan)"
                                       if live else " (read-only: set at start)"),
                read_only=not live, dynamic_typing=True))
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _on_set_parameters(self, params) -> SetParametersResult:
        """``ros2 param set`` on a live parameter: validated like at start (a bad value is
        refused with the reason) and applied between two scans. Read-only ones never get
        here: rclpy refuses them ("Trying to set a read-only parameter")."""
        started = getattr(self, "_initialised", None)
        if started is None or not started.is_set():
            return SetParametersResult(successful=False, reason="the node is still starting")
        values = {name: self.get_parameter(name).value for name in PARAMETERS}
        for prm in params:
            if prm.name not in PARAMETERS:
                continue
            if prm.name not in LIVE_PARAMETERS:
                return SetParametersResult(successful=False, reason=f"{prm.name} is read-only "
                                           "(set at start)")
            values[prm.name] = prm.value
        try:
            new = NodeConfig.from_parameters(values)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        with self._lock:        # between two scans
            self.cfg = new
            self.tracking.set_refine_config(self._tracking_config(new))
            if self.lane_process is not None:
                self.lane_process.set_refine_config(new.refine_config)
            self.odometry.set_relative_covariances(new.relative_cov, new.relative_floor)
            heading_changed = any(p_.name == "heading" for p_ in params)
            if heading_changed:
                self.odometry.set_heading(new.heading)
        if heading_changed:
            self._log.info(self.odometry.describe_heading())
        changed = ", ".join(f"{p_.name}={p_.value!r}" for p_ in params)
        self._log.info(f"parameters changed: {changed} (from the next scan)")
        return SetParametersResult(successful=True)

    def _read_parameters(self) -> NodeConfig:
        return NodeConfig.from_parameters(
            {name: self.get_parameter(name).value for name in PARAMETERS})

    @staticmethod
    def _tracking_config(p: NodeConfig):
        """The tracking lane's GICP settings: the node's, on ``tracking_threads``."""
        return replace(p.refine_config, threads=p.tracking_threads)

    def _load_registrar(self, p: NodeConfig):
        """The network in this process (network every_pair, or refine none)."""
        from ..registration.registrar import Registrar, WeightsError

        sensor = p.sensor_geometry
        try:
            reg = Registrar.load(p.weights, p.device, sensor, p.min_points,
                                 backend=p.backend, compiled_dir=p.compiled_dir or None)
        except (WeightsError, RuntimeError, ValueError) as exc:
            raise ConfigError(f"cannot load the network: {exc}") from None
        self._lane_info = {"trained": bool(reg.trained), "backend": reg.backend,
                           "weights": ("untrained (seeded)" if reg.weights_path is None
                                       and not reg.trained else
                                       str(reg.weights_path or p.weights)),
                           "device": str(reg.device),
                           "image": f"{reg.sensor.height}x{reg.sensor.width}"}
        self.get_logger().info(reg.backend_note)
        if sensor is not None:
            self.get_logger().info(f"sensor {p.sensor} (given): "
                                   f"{reg.adapt_to(sensor, p.extrinsic[:3, :3])}")
        if not reg.trained:
            self.get_logger().warning(
                "the network weights are UNTRAINED (shipped weights missing or "
                "weights:=untrained): the node runs, but its relative poses are meaningless")
        # Warm-up pass: the first forward pass pays one-off initialisation costs.
        rng = np.random.default_rng(0)
        pts = rng.normal(size=(max(2000, 2 * p.min_points), 3)).astype(np.float32) * 10.0
        try:
            reg.register(pts, pts)
        except Exception as exc:  # noqa: BLE001 - a warm-up failure is reported, not fatal
            self.get_logger().warning(f"warm-up registration failed: {exc}")
        return reg

    def _start_lane_process(self, p: NodeConfig):
        """network realtime: the network lane in its own process; waits up to
        LANE_START_WAIT_S for it to load (ConfigError when it fails to)."""
        from ..odometry.lane_process import LaneError, LaneProcess, LaneSpec

        spec = LaneSpec(weights=p.weights, device=p.device, sensor=p.sensor_geometry,
                        min_points=p.min_points, backend=p.backend,
                        compiled_dir=p.compiled_dir or None,
                        mount=self.tracking.mount_rotation, refine=p.refine,
                        refine_config=p.refine_config, torch_threads=p.torch_threads,
                        refine_threads=p.refine_config.threads, nice=p.network_nice,
                        cpus=p.network_cpus, duty=self._lane_duty(p),
                        cache_scans=2 * p.gap + 6)
        lane = LaneProcess(spec, on_result=self._on_lane_answer, on_log=self._on_lane_log)
        try:
            info = lane.wait_ready(LANE_START_WAIT_S)
        except LaneError as exc:
            if lane.error is None:        # still loading: the odometry starts without it
                self.get_logger().warning(f"{exc}: the odometry starts now, the network lane "
                                          "when it is loaded")
                return lane
            lane.close()
            raise ConfigError(f"cannot load the network: {exc}") from None
        self._lane_ready(info)
        return lane

    @staticmethod
    def _lane_duty(p: NodeConfig) -> float:
        """network_duty, with 0 (auto): 1 where the network runs on a GPU, 0.5 on the CPU
        (where its process shares the cores with the tracking lane)."""
        if p.network_duty > 0:
            return p.network_duty
        return 1.0 if str(p.device).startswith("cuda") else 0.5

    def _lane_ready(self, info: Dict[str, Any]) -> None:
        self._lane_info = info
        for note in info.get("notes", ()):
            self._log.info(f"network lane: {note}")
        self._log.info(
            f"network lane ready (pid {info['pid']}, {info['torch_threads']} torch thread(s), "
            f"loaded in {info['load_s']:.1f} s): weights {info['weights']} "
            f"({'trained' if info['trained'] else 'UNTRAINED'}), image {info['image']}, "
            f"device {info['device']}, backend {info['backend']}; {info['describe']}")
        if not info["trained"]:
            self._log.warning("the network weights are UNTRAINED (shipped weights missing or "
                              "weights:=untrained): its relative poses are meaningless")

    def _on_lane_log(self, level: int, line: str) -> None:
        import logging
        if level >= logging.ERROR:
            self._log.error(line)
        else:
            self._log.info(f"network lane: {line}")

    def _on_lane_answer(self, job: PairJob, estimate: Any, lane_ms: float) -> None:
        """The lane's feeder thread: hand the answer to the worker (never dropped)."""
        self._slot.put_answer((job, estimate, lane_ms))

    def _lane_label(self) -> str:
        if self.cfg.network == "off":
            return "off"
        if self.lane_process is not None:
            return (f"realtime (its own process, nice +{self.cfg.network_nice}, duty "
                    f"{self.lane_process.spec.duty:g}: the newest gap pair whenever it is free)")
        return "every_pair (every gap pair before the next scan: the odometry waits for it)"

    def _make_tf_listener(self, p: NodeConfig):
        """A TF buffer + listener for the LiDAR mount, where tf2_ros exists and is wanted."""
        if not p.extrinsic_from_tf or not p.base_frame:
            return None, None
        try:
            from tf2_ros import Buffer, TransformListener  # type: ignore[import-not-found]
        except ImportError:
            self.get_logger().info("tf2_ros is not importable here: the LiDAR mount comes from "
                                   "extrinsic_translation / extrinsic_rotation")
            return None, None
        buf = Buffer()
        return buf, TransformListener(buf, self)

    def _resolve_mount(self, lidar_frame: str) -> bool:
        """Executor thread, for each cloud while TF is looked at: the LiDAR mount from TF.
        -> False while waiting for it before the first scan (the cloud is skipped), True to
        admit the cloud. Once found it is used (and TF no longer read). When tf_timeout
        passes with an extrinsic_* mount, that mount stays. When it passes with the identity
        mount (nothing given, base_frame not the LiDAR frame), the clouds are admitted with
        the identity (the odometry is the LiDAR's own motion, WARNed until TF has it) and TF
        is still read: a mount arriving late restarts the odometry in the base frame."""
        from rclpy.time import Time

        from .msgconv import transform_msg_to_matrix

        p = self.cfg
        now = time.monotonic()
        if self._tf_first_cloud is None:
            self._tf_first_cloud = now
        try:
            E = None
            if self._tf_buffer.can_transform(p.base_frame, lidar_frame, Time()):
                tf = self._tf_buffer.lookup_transform(p.base_frame, lidar_frame, Time())
                E = transform_msg_to_matrix(tf.transform)
        except Exception as exc:  # noqa: BLE001 - a TF failure keeps the parameters
            self._log.warning(f"TF lookup of the LiDAR mount failed ({exc}); using "
                              "extrinsic_translation / extrinsic_rotation")
            self._tf_buffer, self._tf_late = None, False
            return True
        if E is not None:
            waited = now - self._tf_first_cloud
            if self._tf_late:      # scans so far are in the LiDAR's frame: start again
                self._reset_state(f"the LiDAR mount arrived in TF {waited:.1f} s after the "
                                  f"first cloud ({p.base_frame} <- {lidar_frame})",
                                  extrinsic=E)
            else:
                with self._lock:
                    self.odometry.set_extrinsic(E)
            self._mount, self._mount_from_tf, self._tf_late = E, True, False
            note = ("" if np.allclose(E, p.extrinsic, atol=1e-6) else
                    " (it replaces the extrinsic_* parameters)")
            self._log.info(f"LiDAR mount from TF: {p.base_frame} <- {lidar_frame}, "
                           f"translation {np.round(E[:3, 3], 4).tolist()}{note}")
            self._tf_buffer = None
            return True
        if self._tf_late:
            self._warn("tf", f"{now - self._tf_first_cloud:.0f} s after the first cloud: "
                             + identity_mount_text(p.base_frame, lidar_frame, waiting=True))
            return True
        if now - self._tf_first_cloud > p.tf_timeout:
            if lidar_frame != p.base_frame and np.allclose(p.extrinsic, np.eye(4)):
                self._tf_late = True
                self._identity_warned = True      # this warning says it, and repeats
                self._log.warning(
                    f"no transform {p.base_frame} <- {lidar_frame} in TF within "
                    f"{p.tf_timeout:g} s and no extrinsic_* given: going on with the identity "
                    f"mount (the odometry of '{p.base_frame}' is the LiDAR's own motion) and "
                    "still waiting for TF; the odometry restarts in the base frame when the "
                    "mount arrives")
                return True
            self._log.warning(f"no transform {p.base_frame} <- {lidar_frame} in TF within "
                              f"{p.tf_timeout:g} s: using extrinsic_translation / "
                              "extrinsic_rotation")
            self._tf_buffer = None
            return True
        self._log.info(f"waiting for the LiDAR mount in TF ({p.base_frame} <- {lidar_frame}): "
                       "skipping this cloud", throttle_duration_sec=1.0)
        return False

    def _mount_state(self) -> Tuple[str, str]:
        """-> (where the LiDAR mount comes from: "tf", "parameters", "identity" or "none
        needed", the diagnostics' problem line or "")."""
        base, lidar = self.cfg.base_frame, self._enqueued_frame
        if not base or (lidar is not None and lidar == base):
            return "none needed", ""
        if self._tf_late:
            return "identity (waiting for TF)", identity_mount_text(
                base, lidar or "the LiDAR", waiting=True)
        if self._tf_buffer is not None and self.odometry.n_frames == 0:
            return "waiting for TF", ""
        if self._mount_from_tf:
            return "tf", ""
        if not np.allclose(self._mount, np.eye(4)):
            return "parameters", ""
        return "identity", identity_mount_text(base, lidar or "the LiDAR")

    def _warn_identity_mount(self, lidar_frame: str) -> None:
        """Once: LiDAR motion published as base motion because the mount is the identity."""
        self._identity_warned = True
        base = self.cfg.base_frame
        if base and lidar_frame != base and np.allclose(self._mount, np.eye(4)):
            self._log.warning(identity_mount_text(base, lidar_frame))

    def _make_tf_broadcaster(self, enabled: bool):
        # The broadcast itself is not under test in this repository: tf2_ros and tf2_msgs
        # exist as no wheel. The transform it sends is (msgconv.tf_of_odometry, in
        # test_msgconv); a colcon workspace with tf2_ros gets the broadcaster below.
        if not enabled:
            self.get_logger().info("publish_tf is false: odom -> base TF is not broadcast")
            return None
        try:
            from tf2_ros import TransformBroadcaster  # type: ignore[import-not-found]
        except ImportError:
            self.get_logger().info("tf2_ros is not importable here: TF broadcast is off "
                                   "(odometry is still published on regformer/odometry)")
            return None
        return TransformBroadcaster(self)

    # ------------------------------------------------------------------------ receiving scans
    def _skip(self, kind: str, text: Optional[str] = None, warn_as: Optional[str] = None
              ) -> None:
        """Count a cloud skipped for ``kind`` (REJECT_KINDS) and say why, if ``text``
        (throttled per ``warn_as``, default ``kind``)."""
        self.stats.add_rejected(kind)
        if text is not None:
            self._warn(warn_as or kind, text)

    def _warn(self, kind: str, text: str, info: bool = False) -> None:
        """A warning (``info``: an info line, throttled to at least 1 s) throttled to one per
        ``warn_throttle`` seconds per kind of trouble, so that one kind never silences
        another's: rclpy throttles per call site, and every kind comes through this one."""
        throttle = max(self.cfg.warn_throttle, 1.0) if info else self.cfg.warn_throttle
        now = time.monotonic()
        if now - self._warned_at.get(kind, -math.inf) < throttle:
            return
        self._warned_at[kind] = now
        if info:           # two call sites: rclpy keeps one severity per call site
            self._log.info(text)
        else:
            self._log.warning(text)

    def _on_cloud(self, msg: PointCloud2) -> None:
        """Executor thread: decode, check, hand the newest scan to the worker."""
        received = time.monotonic()
        self.stats.add_received()
        try:
            scan = self._receive(msg, received)
            dropped = self._slot.put(scan) if scan is not None else None
        except Exception as exc:  # noqa: BLE001 - never let one message take the node down
            self._skip("points")
            self._log.error(f"skipping a cloud after an unexpected error: "
                            f"{type(exc).__name__}: {exc}", throttle_duration_sec=1.0)
            return
        if dropped is not None:
            self.stats.add_dropped()
            self._behind_since = time.monotonic()
            self._warn("drop", "inference is slower than the input: dropping stale scans "
                       "(latest wins; counts in regformer/diagnostics)", info=True)

    def _receive(self, msg: PointCloud2, received: float) -> Optional[_Received]:
        """Decode -> the LiDAR mount (TF) -> admit (clean) -> the stream's checks -> the scan
        for the worker (None: skipped, counted and said why)."""
        stamp_ns = stamp_to_ns(msg.header.stamp)
        frame_id = self.cfg.lidar_frame or str(msg.header.frame_id)
        t_decode = time.perf_counter()
        try:
            decoded = decode_scan(msg)   # x, y, z and the driver's per-point times
        except PointCloud2Error as exc:
            self._skip("points", f"skipping a cloud that cannot be decoded: {exc}",
                       warn_as="decode")
            return None
        if decoded.note:
            self._log.warning(f"cloud at {stamp_ns * 1e-9:.3f} s: {decoded.note}",
                              throttle_duration_sec=self.cfg.warn_throttle)
        t_mount = time.perf_counter()
        if self._tf_buffer is not None and not self._resolve_mount(frame_id):
            self._skip("tf")            # _resolve_mount says why
            return None
        if not self._identity_warned:
            self._warn_identity_mount(frame_id)
        t_clean = time.perf_counter()
        try:
            admitted = self.tracking.admit(decoded.xyz, stamp_ns, frame_id,
                                           times=decoded.times)
        except ValueError as exc:
            self._skip("points", f"skipping a cloud at {stamp_ns * 1e-9:.3f} s: {exc}")
            return None
        if not self._continues_stream(stamp_ns, frame_id):
            return None
        t_detect = time.perf_counter()
        if self._detect:
            self._detect_sensor(msg)
        t_done = time.perf_counter()
        return _Received(admitted, stamp_ns, frame_id, msg.header.stamp, received,
                         self._generation, decode_ms=(t_mount - t_decode) * 1e3,
                         mount_ms=(t_clean - t_mount) * 1e3, clean_ms=(t_detect - t_clean) * 1e3,
                         detect_ms=(t_done - t_detect) * 1e3)

    def _continues_stream(self, stamp_ns: int, frame_id: str) -> bool:
        """Whether a cloud can follow what was ENQUEUED (stamp strictly later, same frame id;
        a large jump back or a new frame id resets instead, when so configured); if so it
        becomes the newest enqueued. Checked here, so that a bad cloud never displaces a good
        pending one in the latest-wins slot; Odometry checks them again against what it
        ACCEPTED, the state of record (and the only check for its other users: run, eval,
        the pseudo labels)."""
        last = self._last_enqueued_stamp
        problem = stamp_problem(last, stamp_ns)
        if problem and self.cfg.on_time_jump == "reset" and \
                last - stamp_ns > self.cfg.time_jump_threshold * 1e9:
            self._reset_state(f"stamps jumped back by {(last - stamp_ns) * 1e-9:.3f} s (a "
                              "bag that loops or restarts?)")
            problem = None
        if problem:
            self._skip("stamp", f"skipping a cloud: {problem}")
            return False
        problem = frame_problem(self._enqueued_frame, frame_id)
        if problem and self.cfg.on_frame_change == "reset":
            self._reset_state(f"frame id changed from {self._enqueued_frame!r} to "
                              f"{frame_id!r}")
            problem = None
        if problem:
            self._skip("frame", f"skipping a cloud: {problem}")
            return False
        if last is not None and stamp_ns - last > self.cfg.max_prior_gap * 1e9:
            self._log.warning(f"a gap of {(stamp_ns - last) * 1e-9:.3f} s in the stream: "
                              "the motion prior is not used for the next pair",
                              throttle_duration_sec=self.cfg.warn_throttle)
        self._last_enqueued_stamp = stamp_ns
        self._enqueued_frame = frame_id
        return True

    def _detect_sensor(self, msg: PointCloud2) -> None:
        """Executor thread: detect the LiDAR from this cloud (sensor auto); once the stream
        is decided (``sensors.StreamDetection``: DETECT_VOTES clouds detected, or
        DETECT_TRIES tried), the vote of their detections is applied; with none detected,
        the weights' geometry stays."""
        from ..sensors import DETECT_TRIES, apply_overrides, detect_cloud_msg

        p, vote = self.cfg, self._detect_vote
        before = len(vote.found)
        done = vote.add(lambda: detect_cloud_msg(msg))
        if not done:
            if len(vote.found) == before:       # this cloud told nothing
                self._log.info(f"sensor detection: not from this cloud ({vote.last_error}); "
                               "trying the next")
            return
        self._detect = False
        try:
            found, disagreement, n = vote.result()
        except ValueError as exc:
            self._sensor_label = "weights (detection failed)"
            self._log.warning(f"sensor not detected from {DETECT_TRIES} clouds ({exc}): "
                              "the network keeps the weights' geometry; set the sensor "
                              "parameter (or sensor_rows and sensor_fov)")
            return
        if disagreement:
            self._log.warning(f"sensor detection: {disagreement}; taking {found.what} "
                              "(sensor:=NAME fixes it)")
        try:
            geometry = apply_overrides(found.geometry, p.sensor_rows, p.sensor_fov,
                                       p.sensor_columns)
        except ValueError as exc:
            self._sensor_label = "weights (detection unusable)"
            self._log.warning(f"sensor detection: {exc}; the network keeps the weights' "
                              "geometry")
            return
        self._detection = (geometry, found, n)

    def _apply_detection(self) -> None:
        """Worker thread: adapt the network to the detected sensor (once) and to a mount
        found in TF (the lane's process, or the network here)."""
        mount = self._mount[:3, :3]
        if not np.array_equal(mount, self._adapted_mount) \
                and (self._sensor_applied or self._detection is None):
            self._adapted_mount = mount.copy()
            line = self._adapt_network(None, mount)
            if line:
                self._log.info(f"network adapted to the mount from TF: {line}")
        det = self._detection
        if det is None or self._sensor_applied:
            return
        self._sensor_applied = True
        self._adapted_mount = mount.copy()
        geometry, found, clouds = det
        line = self._adapt_network(geometry, mount)
        self._sensor_label = found.what
        how = found.describe() + (f" ({clouds} clouds)" if clouds > 1 else "")
        self._log.info(f"sensor detected: {how}" + (f"; {line}" if line else "")
                       + " (sensor:=NAME or sensor_rows / sensor_fov set it instead)")
        if not found.preset:
            from ..sensors import preset_names
            self._log.warning(
                f"the LiDAR matched no preset ({found.what}): the network's image spans the "
                "FOV measured from the clouds, and the network runs eagerly (about 2x slower) "
                "unless `regformer compile --sensor auto --bag BAG` built it for this geometry "
                "from a recording of the LiDAR. A cropped or self-filtered cloud, "
                "or top channels that only see sky, give this too: name the sensor with "
                f"sensor:=NAME ({', '.join(preset_names())}) or give sensor_rows and sensor_fov")

    def _adapt_network(self, geometry: Any, mount: np.ndarray) -> str:
        """The network's image for this LiDAR geometry (None: the one it has) and mount ->
        a log line ("" when the lane's process answers it in its own log line)."""
        if self.lane_process is not None:
            self.lane_process.set_sensor(geometry, self.tracking.mount_rotation)
            return ""
        reg = self.registrar
        if reg is None:
            return ""
        if geometry is None:
            if reg.lidar is None:
                return ""
            geometry = reg.lidar
        # never compile in the worker (backend aoti would stop the odometry for minutes):
        # a built artifact or eager; the network lane's process (network realtime) may
        line = reg.adapt_to(geometry, mount, build=False)
        if self.cfg.backend == "aoti" and reg.backend == "eager":
            self._log.warning(
                "backend aoti: the network for this LiDAR is not compiled inside the worker "
                "(it would stop the odometry for minutes); it runs eagerly. Build it once "
                f"({reg.compile_hint()}), then restart the node")
        return line

    # --------------------------------------------------------------------------- worker thread
    def _start_worker(self, p: NodeConfig) -> None:
        """Start the worker thread; it builds the tracking lane (and the network where it
        runs in this process), then serves. Returns once they are built; raises what building
        raised (ConfigError ...). The network lane's process (network realtime) is started
        here too."""
        ready = threading.Event()
        self._initialised = threading.Event()
        self._init_error: Optional[BaseException] = None
        self._worker = threading.Thread(target=self._work, args=(p, ready),
                                        name="regformer-tracking", daemon=True)
        self._worker.start()
        ready.wait()
        if self._init_error is not None:
            self._worker.join(timeout=5.0)
            raise self._init_error
        self.lane_process = None
        if p.network == "realtime" and p.refine != "none":
            try:
                self.lane_process = self._start_lane_process(p)
            except BaseException:
                self._stop.set()
                self._slot.close()
                self._worker.join(timeout=5.0)
                raise

    def _build(self, p: NodeConfig) -> None:
        """Worker thread: the tracking lane's pipeline and odometry; the network here where
        it runs in this thread (network every_pair, or refine none)."""
        from ..odometry.lanes import NetworkLane
        from ..registration.registrar import flush_denormals

        flush_denormals()   # this thread's OpenMP pool inherits FTZ / DAZ (see flush_denormals)
        self._lane_info: Dict[str, Any] = {}
        here = p.refine == "none" or p.network == "every_pair"
        self.registrar = None
        try:
            if here:
                if p.torch_threads > 0:
                    import torch
                    torch.set_num_threads(p.torch_threads)
                self.registrar = self._load_registrar(p)
                # one pipeline for both lanes: each scan's preprocessing and encoding shared
                self.pipeline = RegistrationPipeline(self.registrar, refine=p.refine,
                                                     refine_config=self._tracking_config(p),
                                                     odometry=p.odometry_mode)
                self.tracking = self.pipeline
            else:
                self.tracking = RegistrationPipeline(None, refine="gicp",
                                                     refine_config=self._tracking_config(p),
                                                     seeds=("prior", "identity"),
                                                     odometry=p.odometry_mode)
                self.pipeline = None
        except (ValueError, RuntimeError) as exc:
            raise ConfigError(f"cannot build the registration pipeline: {exc}") from None
        self.odometry = Odometry(self.tracking, gap=p.gap, extrinsic=p.extrinsic,
                                 relative_fallback=p.relative_cov,
                                 relative_floor=p.relative_floor,
                                 max_prior_gap_s=p.max_prior_gap, deskew=p.deskew,
                                 deskew_passes=p.deskew_passes, heading=p.heading)
        self.lane = NetworkLane(self.pipeline) if here and p.network != "off" else None

    def _work(self, p: NodeConfig, ready: threading.Event) -> None:
        try:
            self._build(p)
        except BaseException as exc:  # noqa: BLE001 - handed to __init__, which raises it
            self._init_error = exc
            ready.set()
            return
        ready.set()
        while not self._initialised.wait(0.1):   # publishers and slot come after the build
            if self._stop.is_set():
                return
        lane_was_ready = self.lane_process is None or self.lane_process.ready
        while not self._stop.is_set():
            item = self._slot.get_any(timeout=0.2)
            if not lane_was_ready and self.lane_process.ready:
                lane_was_ready = True
                self._lane_ready(self.lane_process.info)
            if item is None:
                continue
            kind, payload = item
            try:
                with self._lock:
                    if kind == "answer":
                        self._pair(*payload)
                    elif payload.generation == self._generation:
                        self._track(payload)      # else taken before a reset: forgotten
            except Exception as exc:  # noqa: BLE001 - the worker must survive anything
                what = "a network pair"
                if kind == "scan":
                    self._skip("registration")
                    what = f"scan at {payload.stamp_ns * 1e-9:.3f} s"
                self._log.error(f"{what} failed: {type(exc).__name__}: {exc}",
                                throttle_duration_sec=1.0)

    def _track(self, scan: _Received) -> None:
        """Worker thread, under the lock: the tracking lane on one scan, its outputs, its gap
        pair to the network lane."""
        taken = time.monotonic()
        self._apply_detection()
        t0 = time.perf_counter()
        try:
            step = self.odometry.process(scan.scan, scan.stamp_ns, scan.frame_id)
        except ScanRejected as exc:
            self._skip(exc.kind, f"skipping the scan at {scan.stamp_ns * 1e-9:.3f} s: {exc}",
                       warn_as="registration")
            return
        self._arrival[step.index] = scan.received
        while len(self._arrival) > self.odometry.gap + 64:
            self._arrival.popitem(last=False)
        if not step.accepted:
            self._skip("verification")
            self._outage = (step.outage_s, step.reason)
            silent = step.outage_s > self.cfg.max_outage
            publish = self.cfg.on_reject != "skip" and not silent
            self._warn(
                "registration", f"scan at {scan.stamp_ns * 1e-9:.3f} s rejected by tracking: "
                f"{step.reason}; " + (
                    f"the prediction published on {self._prediction_topics()}" if publish else
                    f"no verified scan for {step.outage_s:.1f} s > max_outage "
                    f"{self.cfg.max_outage:g} s: no odometry published" if silent
                    else "no odometry published"))
            if publish:
                self._publish(step, scan)
        else:
            self._outage = None
            stages = self._stage_split(scan, step, (time.perf_counter() - t0) * 1e3)
            # arrival -> taken by this thread, beyond the executor thread's stages
            stages["queue_ms"] = max(0.0, (taken - scan.received) * 1e3
                                     - scan.before_worker_ms)
            if step.heading_note:
                self._log.info(step.heading_note)
            elif step.index == 0:
                self._log.info(self.odometry.describe_heading())
            if step.reanchored:
                self._log.info(f"tracking re-anchored at {scan.stamp_ns * 1e-9:.3f} s "
                               "after rejected scans")
            t_pub = time.perf_counter()
            latency_ms = self._publish(step, scan)
            stages["publish_ms"] = (time.perf_counter() - t_pub) * 1e3
            self._stages = stages   # replaced whole: the stats timer reads it
            self.stats.add_processed(latency_ms, step.registration_ms)
            if stages["queue_ms"] > self._period_s() * 500:     # it waited over half a period
                self._behind_since = time.monotonic()
        if step.job is not None:
            self._offer(step.job)

    def _period_s(self) -> float:
        """The stream's scan period, seconds (from the last two verified stamps; 0.1 until
        known)."""
        h = self.odometry._history
        if len(h) == 2 and h[1].stamp_ns > h[0].stamp_ns:
            return min((h[1].stamp_ns - h[0].stamp_ns) * 1e-9, 1.0)
        return 0.1

    def _offer(self, job: PairJob) -> None:
        """A gap pair to the network lane: its process (latest wins), or here, now.

        Real time: while the tracking lane is behind (it dropped a scan, or a scan waited
        over half a period for it, within the last ``network_backoff`` seconds) the pair is
        withheld: the network lane's process then leaves its CPU to tracking."""
        if self.lane_process is not None:
            if not self.lane_process.alive:
                return
            if time.monotonic() - self._behind_since < self.cfg.network_backoff:
                self.stats.add_pair_offered(dropped=True)
                self.n_pairs_withheld += 1
                return
            dropped = self.lane_process.offer(job)
            self.stats.add_pair_offered(dropped is not None)
            return
        if self.lane is None:
            return
        self.stats.add_pair_offered()
        t0 = time.perf_counter()
        est = self.lane.register(job)
        self._pair(job, est, (time.perf_counter() - t0) * 1e3)

    def _pair(self, job: PairJob, estimate: Any, lane_ms: float) -> None:
        """Worker thread, under the lock: a network-lane answer -> relative pose published
        (and tracking re-anchored, where the pair says so)."""
        pair = self.odometry.apply(job, estimate)
        if pair is None:
            return                           # from before a reset
        arrived = self._arrival.get(pair.source_index)
        lag_ms = (time.monotonic() - arrived) * 1e3 if arrived is not None else float("nan")
        # counted before it is sent: a report never lags the relative poses received
        self.stats.add_pair(lag_ms, lane_ms, pair.accepted)
        self._pair_stages = {**pair.stage_ms(), "lane_ms": lane_ms, "lag_ms": lag_ms}
        self._last_pair = pair
        if pair.accepted:
            self._publish_pair(pair)
            if pair.reanchored:
                self._outage = None
                self._log.info(f"tracking re-anchored at {pair.source_stamp_ns * 1e-9:.3f} s "
                               f"by a network pair (from the scan at "
                               f"{pair.target_stamp_ns * 1e-9:.3f} s)")
        elif pair.verified:
            self._warn("pair", f"gap pair at {pair.source_stamp_ns * 1e-9:.3f} s not "
                               f"published: {pair.reason}")

    @staticmethod
    def _stage_split(scan: _Received, step: OdometryStep, process_ms: float) -> Dict[str, float]:
        """Milliseconds of one tracked scan per stage (what ``regformer bench`` prints)."""
        return {"decode_ms": scan.decode_ms, "mount_ms": scan.mount_ms,
                "clean_ms": scan.clean_ms, "detect_ms": scan.detect_ms, **step.stage_ms(),
                "process_ms": process_ms, "scan_ms": scan.before_worker_ms + process_ms}

    def _prediction_topics(self) -> str:
        return TOPIC_PREDICTED + (f" and {TOPIC_ODOMETRY}" if self.cfg.on_reject == "inflate"
                                  else "")

    def _child_frame(self, frame_id: str) -> str:
        return self.cfg.base_frame or frame_id

    def _publish_pair(self, pair: PairStep) -> None:
        """A verified gap pair: its relative pose, preceded by the two scans it connects.

        The pose of the base at the newer scan in the base frame as it was at the older scan:
        header.frame_id the base, header.stamp the OLDER scan's stamp (a PoseStamped's
        meaning, so that tf2 transforming it into odom at its stamp gives the newer scan's
        pose). The newer scan's stamp is in ``relative_pose_scans`` (poses[1])."""
        child = self._child_frame(pair.frame_id)
        rel = PoseWithCovarianceStamped()
        rel.header.stamp.sec, rel.header.stamp.nanosec = ns_to_sec_nanosec(pair.target_stamp_ns)
        rel.header.frame_id = child
        set_pose(rel.pose.pose, pair.relative)
        rel.pose.covariance = covariance_field(pair.relative_cov)
        # which two scans: the older one (the target, identity) and the newer one
        scans = Path()
        scans.header = rel.header
        older, newer = PoseStamped(), PoseStamped()
        older.header.frame_id = newer.header.frame_id = child
        older.header.stamp.sec, older.header.stamp.nanosec = ns_to_sec_nanosec(
            pair.target_stamp_ns)
        older.pose.orientation.w = 1.0
        newer.header.stamp.sec, newer.header.stamp.nanosec = ns_to_sec_nanosec(
            pair.source_stamp_ns)
        newer.pose = rel.pose.pose
        scans.poses = [older, newer]
        self.pub_relative_scans.publish(scans)
        self.pub_relative.publish(rel)

    def _publish(self, step: OdometryStep, scan: _Received) -> float:
        """Publish the odometry of one scan -> latency (ms) from arrival to odometry sent."""
        child = self._child_frame(step.frame_id)
        odom_frame = self.cfg.odom_frame
        odo = OdometryMsg()
        odo.header.stamp = scan.stamp
        odo.header.frame_id = odom_frame
        odo.child_frame_id = child
        set_pose(odo.pose.pose, step.pose)
        odo.pose.covariance = covariance_field(floor_covariance(step.pose_cov, self.cfg.pose_cov))
        v = step.twist
        odo.twist.twist.linear.x, odo.twist.twist.linear.y, odo.twist.twist.linear.z = (
            float(v[0]), float(v[1]), float(v[2]))
        odo.twist.twist.angular.x, odo.twist.twist.angular.y, odo.twist.twist.angular.z = (
            float(v[3]), float(v[4]), float(v[5]))
        if step.relative_cov is not None and step.dt_s:
            twist_cov = step.relative_cov / (step.dt_s ** 2)
        else:
            twist_cov = np.zeros((6, 6))
        twist_cov = floor_covariance(twist_cov, self.cfg.twist_cov)
        if not step.accepted:
            twist_cov = twist_cov * self.odometry.reject_inflation
            if step.twist_cov is not None:       # the outage's own (grows with its length)
                twist_cov = twist_cov + step.twist_cov
        odo.twist.covariance = covariance_field(twist_cov)
        if step.accepted:
            self.pub_odometry.publish(odo)
        else:                  # a prediction: its own topic (and odometry with inflate)
            self.pub_predicted.publish(odo)
            if self.cfg.on_reject == "inflate":
                self.pub_odometry.publish(odo)
        latency_ms = (time.monotonic() - scan.received) * 1e3
        if not step.accepted:
            return latency_ms  # a prediction: no TF, no path entry

        if self.tf_broadcaster is not None:
            self.tf_broadcaster.sendTransform(tf_of_odometry(odo, TransformStamped()))

        ps = PoseStamped()
        ps.header = odo.header
        ps.pose = odo.pose.pose
        self._path.poses.append(ps)
        excess = len(self._path.poses) - self.cfg.path_max_poses
        if excess > 0:
            del self._path.poses[:excess]
        last = self._path_sent_ns
        if last is None or scan.stamp_ns - last >= self.cfg.path_interval * 1e9:
            self._path.header.stamp = scan.stamp
            self.pub_path.publish(self._path)
            self._path_sent_ns = scan.stamp_ns
        return latency_ms

    # ------------------------------------------------------------------------ reset and stats
    def _reset_state(self, why: str, extrinsic: Optional[np.ndarray] = None
                     ) -> Tuple[int, int]:
        """Forget every scan (reset service, stamps jumping back, a new frame id, a LiDAR
        mount arriving late in TF: ``extrinsic`` (4, 4), set with the reset) -> (scans,
        pending scans) forgotten. The next scan starts at the identity pose; the network
        lane's answers to earlier pairs are dropped."""
        with self._lock:
            forgotten = self.odometry.n_frames
            self.odometry.reset()
            if extrinsic is not None:
                self.odometry.set_extrinsic(extrinsic)
            pending = self._slot.clear()
            if self.lane_process is not None:
                self.lane_process.clear()
            self._generation += 1
            self._last_enqueued_stamp = None
            self._enqueued_frame = None
            self._path = Path()
            self._path.header.frame_id = self.cfg.odom_frame
            self._path_sent_ns = None
            self._outage = None
            self._arrival.clear()
            self.n_resets += 1
        self._log.warning(f"{why}: odometry reset ({forgotten} scans and {pending} pending "
                          "forgotten; the next scan starts at the identity pose)")
        return forgotten, pending

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response
                  ) -> Trigger.Response:
        forgotten, pending = self._reset_state("reset service called")
        response.success = True
        response.message = (f"odometry reset: {forgotten} scans and {pending} pending "
                            "forgotten; the next scan starts at the identity pose")
        return response

    def _network_state(self) -> Tuple[List[str], Dict[str, Any]]:
        """The network lane's problems (for the status message) and values."""
        problems: List[str] = []
        info = self._lane_info
        lp = self.lane_process
        values: Dict[str, Any] = {"network": self.cfg.network}
        if lp is not None:
            values.update(network_lane_alive=str(lp.alive).lower(),
                          network_lane_ready=str(lp.ready).lower(),
                          network_lane_busy=str(lp.busy).lower())
            if not lp.alive:
                problems.append(f"network lane stopped: {lp.error or 'its process exited'}; "
                                "odometry goes on without relative poses")
            elif not lp.ready:
                problems.append("network lane still loading (no relative poses yet)")
        if info:
            values.update(weights=info.get("weights", ""), trained=str(info.get(
                "trained", False)).lower(), backend=info.get("backend", ""),
                network_image=info.get("image", ""))
            if not info.get("trained", True):
                problems.append("weights untrained")
        return problems, values

    def _report_stats(self) -> None:
        snap = self.stats.snapshot()
        self._log.info(snap.summary())
        status = DiagnosticStatus()
        status.name = f"{self.get_fully_qualified_name()}: odometry"
        status.hardware_id = self._enqueued_frame or self.cfg.lidar_frame or ""
        problems = []
        rate_in = snap.window_received / snap.window_s if snap.window_s > 0 else 0.0
        rate_out = snap.window_processed / snap.window_s if snap.window_s > 0 else 0.0
        if snap.window_dropped:
            # the load policy: the newest scan is processed, stale ones are dropped (never
            # queued), so the output lags by at most one scan's processing
            problems.append(f"falling behind: {rate_out:.1f} of {rate_in:.1f} Hz processed, "
                            f"{snap.window_dropped} stale scans dropped (latest wins)")
        lane_problems, lane_values = self._network_state()
        problems += lane_problems
        mount, mount_problem = self._mount_state()
        if mount_problem:
            problems.append(mount_problem)
        share = snap.pair_share
        if snap.window_pairs_offered and share < 0.5 and self.lane_process is not None \
                and self.lane_process.alive:
            problems.append(f"the network lane answers {100 * share:.0f} % of the gap pairs "
                            "(the CPU is short: tracking keeps its rate, the network's share "
                            "falls)")
        outage = self._outage
        error = False
        if outage is not None:
            t, why = outage
            error = t > self.cfg.max_outage
            problems.append(f"no verified scan for {t:.1f} s (last reason: {why}); " + (
                f"odometry silent (> max_outage {self.cfg.max_outage:g} s)" if error else
                f"predictions on {self._prediction_topics()}"
                if self.cfg.on_reject != "skip" else "odometry not published"))
        status.level = (DiagnosticStatus.ERROR if error else
                        DiagnosticStatus.WARN if problems else DiagnosticStatus.OK)
        status.message = "; ".join(problems) if problems else "ok"
        odo = self.odometry
        values = {
            "received": snap.received, "processed": snap.processed, "dropped": snap.dropped,
            "rejected": snap.rejected, "drop_rate": f"{snap.drop_rate:.4f}",
            "window_s": f"{snap.window_s:.3f}", "window_received": snap.window_received,
            "window_processed": snap.window_processed, "window_dropped": snap.window_dropped,
            "input_rate_hz": f"{rate_in:.2f}", "processed_rate_hz": f"{rate_out:.2f}",
            "drop_policy": f"latest wins (queue_size {self.cfg.queue_size}): stale scans are "
                           "dropped, the newest is processed next",
            "latency_ms_mean": f"{snap.latency_ms_mean:.2f}",
            "latency_ms_max": f"{snap.latency_ms_max:.2f}",
            "latency_ms_median": f"{snap.latency_ms_median:.2f}",
            "latency_ms_median_total": f"{snap.latency_ms_median_total:.2f}",
            "registration_ms_mean": f"{snap.registration_ms_mean:.2f}",
            "registration_ms_max": f"{snap.registration_ms_max:.2f}",
            "frames": odo.n_frames, "gap": self.cfg.gap,
            "refine": self.cfg.refine, "reanchored": odo.n_reanchored,
            "odometry_mode": self.tracking.odometry_mode, "resets": self.n_resets,
            "map_scans": len(odo.map), "mount": mount,
            "heading_deg": f"{odo.heading_deg:.1f}",
            "heading_decided": str(odo.heading_estimator is None or odo.heading_estimator.heading_deg is not None
                                   ).lower(),
            "outage_s": f"{outage[0]:.2f}" if outage is not None else "0",
            "pairs_offered": snap.pairs_offered, "pairs_answered": snap.pairs_answered,
            "pairs_withheld": self.n_pairs_withheld,
            "pairs_published": snap.pairs_published, "pairs_dropped": snap.pairs_dropped,
            "pairs_inconsistent": odo.n_pairs_inconsistent,
            "pairs_from_chain": odo.n_pairs_from_chain,
            "pairs_reanchored": odo.n_pairs_reanchored,
            "window_pairs_offered": snap.window_pairs_offered,
            "window_pairs_answered": snap.window_pairs_answered,
            "pair_share": f"{snap.pair_share:.3f}",
            "pair_lag_ms_median": f"{snap.pair_lag_ms_median:.2f}",
            "lane_ms_median": f"{snap.lane_ms_median:.2f}",
            "sensor": self._sensor_label, **lane_values,
        }
        for kind, n in snap.rejected_by_kind.items():
            values[f"rejected_{kind}"] = n
        pair = self._last_pair
        if pair is not None:  # the last answered pair's verdict and score
            values.update({"last_pair_score": f"{getattr(pair.estimate, 'score', float('nan')):.3f}",
                           "last_pair_seed": getattr(pair.estimate, "seed", ""),
                           "last_pair_published": str(pair.accepted).lower()})
        step = odo.last_step
        if step is not None:
            values["last_track_score"] = f"{step.score:.3f}"
        # the last tracked scan's time per stage (decode ... map; scan_ms = all of them), and
        # the last pair's in the network lane (projection ... refine; lane_ms, lag_ms)
        values.update({f"last_{k}": f"{v:.2f}" for k, v in self._stages.items()})
        values.update({f"last_pair_{k}": f"{v:.2f}" for k, v in self._pair_stages.items()})
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        arr = DiagnosticArray()
        arr.header.stamp = self.get_clock().now().to_msg()
        arr.status = [status]
        self.pub_diag.publish(arr)

    def close(self) -> None:
        """Stop the worker thread and the network lane's process (pending scans are
        discarded)."""
        self._stop.set()
        self._slot.close()
        self._worker.join(timeout=5.0)
        if getattr(self, "lane_process", None) is not None:
            self.lane_process.close()


def usage() -> str:
    """--help text: how to start the node, its topics and every parameter with its default."""
    import textwrap
    lines = ["usage: registration_node [--ros-args -p NAME:=VALUE ... | --params-file FILE "
             "| -r points:=TOPIC | -r __ns:=/NS]", "",
             "RegFormer LiDAR odometry node. Subscribes to 'points' (sensor_msgs/PointCloud2);",
             f"publishes {TOPIC_RELATIVE}, {TOPIC_RELATIVE_SCANS}, {TOPIC_ODOMETRY},",
             f"{TOPIC_PREDICTED}, {TOPIC_PATH}, {TOPIC_DIAGNOSTICS};",
             f"serves {SERVICE_RESET} (std_srvs/Trigger).", "", "parameters (default):"]
    for name, (default, meaning) in PARAMETERS.items():
        lines.append(f"  {name} ({default!r})")
        lines.extend(textwrap.wrap(meaning, 76, initial_indent="      ",
                                   subsequent_indent="      "))
    lines.append("  use_sim_time (False)")
    lines.append("      standard ROS parameter: run on /clock (bag replay with --clock)")
    return "\n".join(lines)


def main(args: Optional[List[str]] = None) -> int:
    """Console entry point ``registration_node`` (ROS arguments after ``--ros-args``)."""
    from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

    argv = list(sys.argv if args is None else args)
    own = argv[1:argv.index("--ros-args")] if "--ros-args" in argv else argv[1:]
    if "-h" in own or "--help" in own:
        print(usage())
        return 0
    rclpy.init(args=argv)
    node = None
    try:
        try:
            node = RegistrationNode()
        except ConfigError as exc:
            rclpy.logging.get_logger(NODE_NAME).fatal(f"bad configuration: {exc}")
            return 1
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        try:
            executor.spin()
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        return 0
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()


if __name__ == "__main__":
    sys.exit(main())
