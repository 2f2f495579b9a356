"""rosbag2 reading and writing with the ``rosbags`` library (no ROS installation needed).

Pure functions over typed messages, no global state (the Jazzy typestore is built once and
cached, read-only). Bags are written in rosbag2 format version 9 (ROS 2 Jazzy) with the MCAP or
the SQLite3 storage plugin; reading goes through ``rosbags.highlevel.AnyReader``, so rosbag2
directories, bare ``.mcap`` / ``.db3`` files and ROS 1 ``.bag`` files all work, and message
definitions stored in the bag are honoured.

Errors:
    * ``BagError``: the bag is missing, truncated or corrupt, a topic is missing (the message
      lists the topics present) or has the wrong type, or an output bag already exists.
    * ``BagWarning``: one message could not be decoded; it is skipped (the warning names the
      topic and the message's index on it) and reading goes on.

Clouds are ``sensor_msgs/msg/PointCloud2`` with float32 ``x, y, z, intensity`` fields, built and
decoded by :mod:`regformer_ros.ros.pointcloud2`. Ground truth is ``nav_msgs/msg/Odometry`` with
``header.frame_id`` = the odom frame and ``child_frame_id`` = the LiDAR frame (REP-105), the
pose being the LiDAR-frame KITTI pose ``Tr^-1 P_cam Tr`` (identity at KITTI frame 0).
"""
from __future__ import annotations

import functools
import shutil
import sqlite3
import struct
import warnings
from pathlib import Path
from typing import Any, Dict, Iterator, List, NamedTuple, Optional, Sequence, Tuple, Union

import numpy as np

from ..ros.msgconv import ns_to_sec_nanosec, pose_fields, pose_msg_to_matrix, pose_of, stamp_to_ns
from .kitti import KittiSequence

POINTCLOUD2 = "sensor_msgs/msg/PointCloud2"
ODOMETRY = "nav_msgs/msg/Odometry"
#: Pose message types that :func:`read_bag_odometry` accepts.
POSE_TYPES = (ODOMETRY, "geometry_msgs/msg/PoseStamped",
              "geometry_msgs/msg/PoseWithCovarianceStamped")
#: Fields of the clouds written by :func:`write_kitti_bag`.
CLOUD_FIELDS = ("x", "y", "z", "intensity")
#: Storage plugin names accepted by :func:`write_kitti_bag`.
STORAGES = ("mcap", "sqlite3")
#: rosbag2 metadata version written (9 = ROS 2 Jazzy).
BAG_VERSION = 9


class BagError(RuntimeError):
    """A bag cannot be read or written: missing, truncated, corrupt, wrong topic or type."""


class BagWarning(UserWarning):
    """A single message could not be decoded and was skipped."""


class TopicInfo(NamedTuple):
    """What :func:`bag_topics` reports per topic."""

    msgtype: str
    count: int


class BagMessage(NamedTuple):
    """One message as :func:`iter_bag_messages` yields it.

    Attributes:
        topic, msgtype: the connection's topic and type (e.g. ``sensor_msgs/msg/PointCloud2``).
        stamp_ns: the bag's receive (log) time stamp, integer nanoseconds.
        rawdata: the serialized CDR bytes, as stored (publishable as is by rclpy).
        msg: the deserialized rosbags message, or None (``deserialize=False``, or it failed).
    """

    topic: str
    msgtype: str
    stamp_ns: int
    rawdata: bytes
    msg: Any


@functools.lru_cache(maxsize=1)
def jazzy_typestore():
    """The rosbags ROS 2 Jazzy typestore (built once; treat as read-only)."""
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


def _pc2():
    from ..ros import pointcloud2  # another module of the package; imported lazily
    return pointcloud2


# ---------------------------------------------------------------------------------------------
# reading
# ---------------------------------------------------------------------------------------------

#: Exceptions that mean "the storage is unreadable" (truncated / corrupt files).
def _storage_errors() -> Tuple[type, ...]:
    from rosbags.highlevel import AnyReaderError
    from rosbags.rosbag1 import ReaderError as ReaderError1
    from rosbags.rosbag2 import ReaderError as ReaderError2
    errs: List[type] = [AnyReaderError, ReaderError1, ReaderError2, sqlite3.Error, struct.error,
                        EOFError, OSError, KeyError, IndexError, ValueError, TypeError,
                        AssertionError]
    try:
        from rosbags.serde import SerdeError
        errs.append(SerdeError)
    except ImportError:  # pragma: no cover
        pass
    try:
        from rosbags.typesys import TypesysError
        errs.append(TypesysError)
    except ImportError:  # pragma: no cover
        pass
    try:
        from compression import zstd as _z  # python >= 3.14
    except ImportError:
        try:
            from backports import zstd as _z
        except ImportError:  # pragma: no cover
            _z = None
    if _z is not None and hasattr(_z, "ZstdError"):
        errs.append(_z.ZstdError)
    return tuple(errs)


class _BagReader:
    """Context manager around AnyReader that turns storage failures into BagError."""

    def __init__(self, bag_path: Union[str, Path]):
        self.path = Path(bag_path)
        self.reader = None

    def __enter__(self):
        from rosbags.highlevel import AnyReader
        if not self.path.exists():
            raise BagError(f"bag not found: {self.path}")
        if self.path.is_dir() and not (self.path / "metadata.yaml").is_file():
            raise BagError(f"{self.path} is not a rosbag2 bag (no metadata.yaml)")
        try:
            self.reader = AnyReader([self.path], default_typestore=jazzy_typestore())
            self.reader.open()
        except BagError:
            raise
        except _storage_errors() as exc:
            self.reader = None
            raise BagError(f"cannot open bag {self.path}: {_describe(exc)}") from exc
        return self.reader

    def __exit__(self, *exc_info):
        if self.reader is not None and self.reader.stack is not None:
            try:
                self.reader.close()
            except Exception:  # pragma: no cover - closing a broken reader
                pass
        return False


def _describe(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return f"{type(exc).__name__}: {text}" if not text.startswith(type(exc).__name__) else text


def _topics_of(reader) -> Dict[str, TopicInfo]:
    out: Dict[str, TopicInfo] = {}
    for name, info in reader.topics.items():
        out[name] = TopicInfo(str(info.msgtype), int(info.msgcount))
    return out


def _topic_list(topics: Dict[str, TopicInfo]) -> str:
    if not topics:
        return "none"
    return ", ".join(f"{t} ({i.msgtype}, {i.count})" for t, i in sorted(topics.items()))


def _connections(reader, path: Path, topics: Sequence[str],
                 msgtypes: Optional[Sequence[str]] = None):
    present = _topics_of(reader)
    conns = []
    for topic in topics:
        if topic not in present:
            raise BagError(f"topic {topic!r} not in bag {path}; topics present: "
                           f"{_topic_list(present)}")
        if msgtypes is not None and present[topic].msgtype not in msgtypes:
            want = " or ".join(msgtypes)
            raise BagError(f"topic {topic!r} in bag {path} has type {present[topic].msgtype}, "
                           f"expected {want}")
        conns.extend(c for c in reader.connections if c.topic == topic)
    return conns


def _messages(reader, path: Path, conns) -> Iterator[Tuple[Any, int, bytes]]:
    """reader.messages(conns) with storage failures turned into BagError."""
    errors = _storage_errors()
    it = reader.messages(connections=conns)
    count = 0
    while True:
        try:
            item = next(it)
        except StopIteration:
            return
        except errors as exc:
            raise BagError(f"bag {path} is truncated or corrupt (after {count} messages): "
                           f"{_describe(exc)}") from exc
        count += 1
        yield item


def bag_topics(bag_path: Union[str, Path]) -> Dict[str, TopicInfo]:
    """Topics of a bag -> {topic: TopicInfo(msgtype, count)} (counts from the bag's index)."""
    with _BagReader(bag_path) as reader:
        return _topics_of(reader)


def iter_bag_messages(bag_path: Union[str, Path], topics: Optional[Sequence[str]] = None,
                      deserialize: bool = True) -> Iterator[BagMessage]:
    """Yield the raw (and deserialized) messages of a bag in time order.

    Args:
        bag_path: rosbag2 directory (or a bare .mcap / .db3, or a ROS 1 .bag).
        topics: topics to read (each must exist: BagError otherwise); None reads all.
        deserialize: also deserialize each message (rosbags dataclass in ``msg``); a message
            that fails to deserialize gives a BagWarning and ``msg=None`` (rawdata is kept).
    Yields:
        BagMessage(topic, msgtype, stamp_ns (log time), rawdata (CDR bytes), msg).
    Raises:
        BagError: missing / truncated / corrupt bag, missing topic.
    """
    path = Path(bag_path)
    with _BagReader(path) as reader:
        conns = list(reader.connections) if topics is None else _connections(reader, path, topics)
        index: Dict[str, int] = {}
        for conn, stamp, raw in _messages(reader, path, conns):
            i = index.get(conn.topic, 0)
            index[conn.topic] = i + 1
            msg = None
            if deserialize:
                try:
                    msg = reader.deserialize(raw, conn.msgtype)
                except Exception as exc:  # noqa: BLE001 - one bad message must not stop a replay
                    warnings.warn(f"{conn.topic} message {i} ({conn.msgtype}) could not be "
                                  f"deserialized: {_describe(exc)}", BagWarning, stacklevel=2)
            yield BagMessage(conn.topic, conn.msgtype, int(stamp), bytes(raw), msg)


def iter_bag_clouds(bag_path: Union[str, Path], topic: str = "/points",
                    intensity: Union[bool, str] = True, skip_nans: bool = True
                    ) -> Iterator[Tuple[int, str, np.ndarray]]:
    """Yield the point clouds of one PointCloud2 topic in time order.

    Args:
        bag_path: the bag.
        topic: a sensor_msgs/msg/PointCloud2 topic.
        intensity: True -> (N, 4) x, y, z, intensity; a cloud without an intensity field gets a
            zero column (one BagWarning for the topic). False -> (N, 3). ``"auto"`` -> (N, 4)
            where the cloud has intensity, else (N, 3).
        skip_nans: drop points with a non-finite x, y or z.
    Yields:
        (stamp_ns: int (header.stamp), frame_id: str (header.frame_id), points (N, 4|3) float32).
        A message that fails to decode gives a BagWarning naming its index and is skipped.
    Raises:
        BagError: missing / truncated / corrupt bag, missing topic, or a topic of another type.
    """
    if intensity not in (True, False, "auto"):
        raise ValueError(f"intensity must be True, False or 'auto', got {intensity!r}")
    pc2 = _pc2()
    path = Path(bag_path)
    warned_no_intensity = False
    with _BagReader(path) as reader:
        conns = _connections(reader, path, [topic], [POINTCLOUD2])
        for i, (conn, _stamp, raw) in enumerate(_messages(reader, path, conns)):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                has_i = "intensity" in pc2.field_names(msg)
                want_i = has_i if intensity == "auto" else bool(intensity) and has_i
                pts = pc2.decode_xyz(msg, intensity=want_i, skip_nans=skip_nans)
                stamp_ns = stamp_to_ns(msg.header.stamp)
                frame_id = str(msg.header.frame_id)
            except Exception as exc:  # noqa: BLE001 - report and skip, never crash
                warnings.warn(f"{topic} message {i}: cannot decode PointCloud2, skipped: "
                              f"{_describe(exc)}", BagWarning, stacklevel=2)
                continue
            if intensity is True and not has_i:
                if not warned_no_intensity:
                    warnings.warn(f"{topic}: clouds have no 'intensity' field (fields: "
                                  f"{', '.join(pc2.field_names(msg))}); using zeros",
                                  BagWarning, stacklevel=2)
                    warned_no_intensity = True
                pts = np.concatenate([pts, np.zeros((len(pts), 1), np.float32)], axis=1)
            yield stamp_ns, frame_id, pts


def match_stamps(ref_stamps_ns: np.ndarray, stamps_ns: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """Exact stamp matching, e.g. scans to ground-truth poses.

    Args:
        ref_stamps_ns: (M,) sorted stamps (e.g. from ``read_bag_odometry``).
        stamps_ns: (N,) stamps to look up.
    Returns:
        idx (N,) index into ``ref_stamps_ns`` (meaningful where ok), ok (N,) bool: exact match.
    """
    ref = np.asarray(ref_stamps_ns, dtype=np.int64)
    stamps = np.asarray(stamps_ns, dtype=np.int64)
    if len(ref) == 0:
        return np.zeros(len(stamps), dtype=np.int64), np.zeros(len(stamps), dtype=bool)
    idx = np.minimum(np.searchsorted(ref, stamps), len(ref) - 1)
    return idx, ref[idx] == stamps


def read_bag_odometry(bag_path: Union[str, Path], topic: str = "/ground_truth"
                      ) -> Tuple[np.ndarray, np.ndarray]:
    """Read a pose topic (nav_msgs/Odometry, PoseStamped or PoseWithCovarianceStamped).

    Returns:
        (stamps_ns (N,) int64 from header.stamp, poses (N, 4, 4) float64). A message that fails
        to decode gives a BagWarning with its index and is skipped.
    Raises:
        BagError: missing / truncated / corrupt bag, missing topic, or a topic of another type.
    """
    path = Path(bag_path)
    stamps: List[int] = []
    poses: List[np.ndarray] = []
    with _BagReader(path) as reader:
        conns = _connections(reader, path, [topic], POSE_TYPES)
        for i, (conn, _stamp, raw) in enumerate(_messages(reader, path, conns)):
            try:
                msg = reader.deserialize(raw, conn.msgtype)
                T = pose_msg_to_matrix(pose_of(msg))
                s = stamp_to_ns(msg.header.stamp)
            except Exception as exc:  # noqa: BLE001
                warnings.warn(f"{topic} message {i}: cannot decode {conn.msgtype}, skipped: "
                              f"{_describe(exc)}", BagWarning, stacklevel=2)
                continue
            stamps.append(s)
            poses.append(T)
    if not poses:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 4, 4))
    return np.asarray(stamps, dtype=np.int64), np.stack(poses)


# ---------------------------------------------------------------------------------------------
# writing
# ---------------------------------------------------------------------------------------------


def kitti_stamps_ns(times_s: np.ndarray, base_epoch_ns: int = 0) -> np.ndarray:
    """KITTI times.txt seconds -> (N,) int64 nanoseconds ``base_epoch_ns + round(t * 1e9)``.

    Raises:
        BagError: the stamps are not strictly increasing (the frame is named) or negative.
    """
    t = np.asarray(times_s, dtype=np.float64).reshape(-1)
    if not np.all(np.isfinite(t)):
        raise BagError(f"times.txt has a non-finite stamp at frame {int(np.argmax(~np.isfinite(t)))}")
    ns = int(base_epoch_ns) + np.round(t * 1e9).astype(np.int64)
    if len(ns) and ns.min() < 0:
        raise BagError(f"negative stamp at frame {int(np.argmin(ns))}: {int(ns.min())} ns "
                       "(raise base_epoch_ns)")
    d = np.diff(ns)
    if np.any(d <= 0):
        k = int(np.argmax(d <= 0))
        raise BagError(f"times.txt is not strictly increasing: frame {k + 1} ({t[k + 1]!r} s) "
                       f"<= frame {k} ({t[k]!r} s)")
    return ns


def _odometry_msg(ts, T: np.ndarray, stamp_ns: int, odom_frame: str, child_frame: str):
    ty = ts.types
    Time = ty["builtin_interfaces/msg/Time"]
    Header = ty["std_msgs/msg/Header"]
    Point = ty["geometry_msgs/msg/Point"]
    Quaternion = ty["geometry_msgs/msg/Quaternion"]
    Pose = ty["geometry_msgs/msg/Pose"]
    Vector3 = ty["geometry_msgs/msg/Vector3"]
    Twist = ty["geometry_msgs/msg/Twist"]
    PoseWithCovariance = ty["geometry_msgs/msg/PoseWithCovariance"]
    TwistWithCovariance = ty["geometry_msgs/msg/TwistWithCovariance"]
    Odometry = ty[ODOMETRY]
    (px, py, pz), (x, y, z, w) = pose_fields(T)
    sec, nanosec = ns_to_sec_nanosec(stamp_ns)
    return Odometry(
        header=Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=odom_frame),
        child_frame_id=child_frame,
        pose=PoseWithCovariance(
            pose=Pose(position=Point(x=px, y=py, z=pz),
                      orientation=Quaternion(x=x, y=y, z=z, w=w)),
            covariance=np.zeros(36, dtype=np.float64)),
        twist=TwistWithCovariance(
            twist=Twist(linear=Vector3(x=0.0, y=0.0, z=0.0),
                        angular=Vector3(x=0.0, y=0.0, z=0.0)),
            covariance=np.zeros(36, dtype=np.float64)),
    )


def cloud_to_cdr(points: np.ndarray, stamp_ns: int, frame_id: str,
                 fields: Sequence[str] = CLOUD_FIELDS) -> bytes:
    """(N, K) points -> CDR bytes of a sensor_msgs/msg/PointCloud2 (float32 fields)."""
    ts = jazzy_typestore()
    msg = _pc2().encode(points, frame_id=frame_id, stamp=int(stamp_ns), fields=tuple(fields),
                        msg_cls=ts.types[POINTCLOUD2], typestore=ts)
    return bytes(ts.serialize_cdr(msg, POINTCLOUD2))


def write_kitti_bag(seq: KittiSequence, out_path: Union[str, Path], points_topic: str = "/points",
                    gt_topic: Optional[str] = "/ground_truth", frame_id: str = "velodyne",
                    odom_frame: str = "odom", storage: str = "mcap", start: int = 0,
                    stop: Optional[int] = None, base_epoch_ns: int = 0, progress: bool = True
                    ) -> Dict[str, Any]:
    """Convert a KITTI sequence (frames start..stop-1) to a rosbag2 bag.

    Every frame becomes a sensor_msgs/msg/PointCloud2 on ``points_topic`` (x, y, z, intensity
    float32, header.frame_id = ``frame_id``) and, where the sequence has ground truth, a
    nav_msgs/msg/Odometry on ``gt_topic`` (LiDAR-frame pose ``Tr^-1 P_cam Tr`` of the KITTI
    file, not re-based at ``start``; header.frame_id = ``odom_frame``, child_frame_id =
    ``frame_id``; zero twist and covariance). Header stamps and bag log times are
    ``base_epoch_ns + round(times[i] * 1e9)``.

    Args:
        seq: the sequence.
        out_path: rosbag2 directory to create (must not exist).
        gt_topic: None or "" writes no ground truth.
        storage: ``"mcap"`` or ``"sqlite3"``.
        start, stop: frame range [start, stop) (stop None = the end).
        base_epoch_ns: added to every stamp (KITTI times start at 0.0).
        progress: show a tqdm bar.
    Returns:
        {'path', 'storage', 'frames', 'gt_messages', 'first_stamp_ns', 'last_stamp_ns',
         'points_topic', 'gt_topic'}.
    Raises:
        BagError: out_path exists, stamps not strictly increasing, writing failed (the partial
            bag is removed). ValueError: bad frame range / storage / topic names.
        KittiFormatError: a scan cannot be read (the partial bag is removed).
    """
    from rosbags.rosbag2 import StoragePlugin, Writer, WriterError

    out = Path(out_path)
    if storage not in STORAGES:
        raise ValueError(f"unknown storage {storage!r}; choose one of {', '.join(STORAGES)}")
    for name, t in (("points_topic", points_topic), ("gt_topic", gt_topic or "/x")):
        if not t.startswith("/") or len(t) < 2 or " " in t:
            raise ValueError(f"{name} {t!r} is not an absolute topic name")
    if gt_topic and gt_topic == points_topic:
        raise ValueError(f"points_topic and gt_topic are both {points_topic!r}")
    if not frame_id or not odom_frame:
        raise ValueError("frame_id and odom_frame must be non-empty")
    n = len(seq)
    stop = n if stop is None else int(stop)
    start = int(start)
    if not 0 <= start < stop <= n:
        raise ValueError(f"bad frame range [{start}, {stop}) for sequence {seq.seq} of {n} frames")
    if out.exists():
        raise BagError(f"{out} exists already; refusing to overwrite it")
    stamps = kitti_stamps_ns(seq.times, base_epoch_ns)[start:stop]
    poses = seq.poses_lidar[start:stop] if (gt_topic and seq.has_ground_truth) else None

    ts = jazzy_typestore()
    plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
    from tqdm import tqdm

    n_gt = 0
    try:
        with Writer(out, version=BAG_VERSION, storage_plugin=plugin) as writer:
            writer.set_custom_data("regformer_ros.source",
                                   f"kitti {seq.root} sequence {seq.seq} frames {start}:{stop}")
            c_pts = writer.add_connection(points_topic, POINTCLOUD2, typestore=ts)
            c_gt = writer.add_connection(gt_topic, ODOMETRY, typestore=ts) \
                if poses is not None else None
            bar = tqdm(range(start, stop), desc=f"kitti2bag {seq.seq}", unit="scan",
                       disable=not progress, leave=False)
            for k, i in enumerate(bar):
                s = int(stamps[k])
                writer.write(c_pts, s, cloud_to_cdr(seq.scan(i), s, frame_id))
                if c_gt is not None:
                    odo = _odometry_msg(ts, poses[k], s, odom_frame, frame_id)
                    writer.write(c_gt, s, ts.serialize_cdr(odo, ODOMETRY))
                    n_gt += 1
    except BaseException as exc:
        shutil.rmtree(out, ignore_errors=True)  # we checked it did not exist: ours to remove
        if isinstance(exc, WriterError):
            raise BagError(f"cannot write bag {out}: {exc}") from exc
        raise
    return {
        "path": out, "storage": storage, "frames": stop - start, "gt_messages": n_gt,
        "first_stamp_ns": int(stamps[0]), "last_stamp_ns": int(stamps[-1]),
        "points_topic": points_topic, "gt_topic": gt_topic if n_gt else None,
    }
