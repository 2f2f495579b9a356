"""sensor_msgs/PointCloud2 <-> numpy, for rclpy and rosbags messages alike.

Pure numpy: importing this module needs neither rclpy nor rosbags. Messages are duck-typed on
their attributes (``height``, ``width``, ``fields[i].{name, offset, datatype, count}``,
``is_bigendian``, ``point_step``, ``row_step``, ``data``, ``is_dense``), so the same code reads

* rclpy messages (``sensor_msgs.msg.PointCloud2``; ``data`` is an ``array.array('B')``),
* rosbags messages (``typestore.types['sensor_msgs/msg/PointCloud2']``; ``data`` is a numpy
  ``uint8`` array),
* anything else with those attributes (``data`` may be ``bytes``, ``bytearray``, a
  ``memoryview`` or a list of ints).

Decoding is a read-only numpy structured view over the message buffer (one row of the view
per point, ``itemsize = point_step``, rows ``row_step`` bytes apart), from which only the
requested fields are copied, once, into the result. Any layout is accepted: arbitrary field
offsets, padding between and after the fields (32-byte Velodyne, 48-byte Ouster), odd
``point_step`` values (unaligned reads are fine), padded rows (``row_step > width *
point_step``), organised clouds (``height > 1``), every ``PointField`` datatype, big-endian
data and fields with ``count > 1``. The message buffer is never written to and the result
never aliases it.

Layout problems raise :class:`PointCloud2Error` (a ``ValueError``) naming what is wrong;
nothing is guessed and nothing is silently mis-read.

Public API::

    decode(msg, fields=("x", "y", "z"), skip_nans=True, dtype=np.float32) -> (N, K) array
    decode_xyz(msg, intensity=False, skip_nans=True) -> (N, 3) or (N, 4) float32
    decode_scan(msg) -> DecodedScan(xyz (N, 3) float32, times (N,) float64 s or None, ...)
    encode(points, frame_id="", stamp=0, fields=None, msg_cls=None, typestore=None) -> msg
    field_names(msg) -> tuple of str
"""
from __future__ import annotations

import sys
from typing import Any, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np

from .msgconv import ns_to_sec_nanosec, stamp_to_ns

__all__ = [
    "PointCloud2Error",
    "DATATYPES",
    "DATATYPE_NAMES",
    "decode",
    "decode_xyz",
    "decode_scan",
    "DecodedScan",
    "TIME_FIELDS",
    "encode",
    "field_names",
]


class PointCloud2Error(ValueError):
    """A PointCloud2 message is malformed or lacks a requested field."""


#: PointField datatype constant -> numpy type code (byte order added at decode time).
DATATYPES: Dict[int, str] = {
    1: "i1",  # INT8
    2: "u1",  # UINT8
    3: "i2",  # INT16
    4: "u2",  # UINT16
    5: "i4",  # INT32
    6: "u4",  # UINT32
    7: "f4",  # FLOAT32
    8: "f8",  # FLOAT64
}

#: PointField datatype constant -> its name in sensor_msgs/PointField.
DATATYPE_NAMES: Dict[int, str] = {
    1: "INT8", 2: "UINT8", 3: "INT16", 4: "UINT16",
    5: "INT32", 6: "UINT32", 7: "FLOAT32", 8: "FLOAT64",
}

_FLOAT32 = 7
_COORDS = ("x", "y", "z")


# --------------------------------------------------------------------------------------------
# Decoding
# --------------------------------------------------------------------------------------------

def field_names(msg: Any) -> Tuple[str, ...]:
    """Names of the fields of a PointCloud2 message, in message order."""
    return tuple(str(f.name) for f in msg.fields)


def _uint(msg: Any, name: str) -> int:
    value = getattr(msg, name, None)
    if value is None:
        raise PointCloud2Error(f"not a PointCloud2 message: it has no {name!r} attribute")
    try:
        value = int(value)
    except (TypeError, ValueError):
        raise PointCloud2Error(f"PointCloud2 {name} is not an integer: {value!r}") from None
    if value < 0:
        raise PointCloud2Error(f"PointCloud2 {name} is negative: {value}")
    return value


def _as_uint8(data: Any) -> np.ndarray:
    """The message's ``data`` as a 1-D uint8 array, without copying when it is a byte buffer.

    The result may be writable (it shares memory with ``array.array`` or numpy data); callers
    only ever read from views that they mark read-only.
    """
    if isinstance(data, np.ndarray):
        if data.dtype == np.uint8 or data.dtype == np.int8:
            flat = data.reshape(-1)  # a view unless non-contiguous (then a copy; still read-only use)
            return flat.view(np.uint8)
        arr = data
    else:
        try:
            mv = memoryview(data)
        except TypeError:
            mv = None
        if mv is not None and mv.itemsize == 1:
            if mv.c_contiguous:
                return np.frombuffer(mv, dtype=np.uint8)
            return np.frombuffer(mv.tobytes(), dtype=np.uint8)
        try:
            arr = np.asarray(data)
        except Exception:  # pragma: no cover - exotic containers
            raise PointCloud2Error(
                f"PointCloud2 data of type {type(data).__name__} is not a byte buffer") from None
    # A sequence of byte values held as wider integers (e.g. a hand-built list or int64 array).
    arr = arr.reshape(-1)
    if arr.size == 0:
        return np.zeros(0, dtype=np.uint8)
    if arr.dtype.kind not in "iu":
        raise PointCloud2Error(
            f"PointCloud2 data must hold bytes, got an array of dtype {arr.dtype}")
    if arr.min() < 0 or arr.max() > 255:
        raise PointCloud2Error("PointCloud2 data holds values outside [0, 255]")
    return arr.astype(np.uint8)


def _field_desc(field: Any) -> str:
    dt = int(field.datatype)
    return (f"field {str(field.name)!r} (offset {int(field.offset)}, "
            f"{DATATYPE_NAMES.get(dt, f'datatype {dt}')} x {int(field.count)})")


def _layout(msg: Any, names: Sequence[str], big_endian: bool, point_step: int
            ) -> Tuple[np.dtype, List[Tuple[str, int]]]:
    """Build the structured dtype of the requested fields.

    Returns the dtype (only the requested fields; ``itemsize = point_step``) and, per requested
    name in request order, ``(name, count)``.
    """
    order = ">" if big_endian else "<"
    by_name: Dict[str, Any] = {}
    duplicates = set()
    for f in msg.fields:
        name = str(f.name)
        if name in by_name:
            duplicates.add(name)
        by_name.setdefault(name, f)
        dt = int(f.datatype)
        offset = int(f.offset)
        if offset < 0:
            raise PointCloud2Error(f"{_field_desc(f)} has a negative offset")
        if dt not in DATATYPES:
            continue  # only an error if this field is requested (checked below)
        count = max(int(f.count), 1)
        end = offset + np.dtype(DATATYPES[dt]).itemsize * count
        if end > point_step:
            raise PointCloud2Error(
                f"{_field_desc(f)} ends at byte {end}, beyond point_step {point_step}")

    present = ", ".join(repr(n) for n in by_name) or "none"
    fmt_names, fmt_formats, fmt_offsets = [], [], []
    columns: List[Tuple[str, int]] = []
    for name in names:
        f = by_name.get(name)
        if f is None:
            raise PointCloud2Error(
                f"PointCloud2 has no field {name!r} (fields present: {present})")
        if name in duplicates:
            raise PointCloud2Error(f"PointCloud2 has more than one field named {name!r}")
        dt = int(f.datatype)
        if dt not in DATATYPES:
            raise PointCloud2Error(
                f"{_field_desc(f)} has unknown datatype {dt}; known: "
                + ", ".join(f"{k}={v}" for k, v in DATATYPE_NAMES.items()))
        count = max(int(f.count), 1)
        columns.append((name, count))
        if name in fmt_names:
            continue
        base = order + DATATYPES[dt]
        fmt_names.append(name)
        fmt_formats.append(base if count == 1 else (base, (count,)))
        fmt_offsets.append(int(f.offset))
    sdt = np.dtype({"names": fmt_names, "formats": fmt_formats,
                    "offsets": fmt_offsets, "itemsize": point_step})
    return sdt, columns


def decode(msg: Any, fields: Sequence[str] = _COORDS, skip_nans: bool = True,
           dtype: Any = np.float32) -> np.ndarray:
    """Decode the requested fields of a PointCloud2 into an (N, K) array.

    Args:
        msg: a PointCloud2 (rclpy, rosbags or any object with the same attributes). Not
            modified.
        fields: names of the fields to read, in output column order. A field with
            ``count = c > 1`` contributes ``c`` consecutive columns (its elements in order), so
            ``K = sum(count)`` over the requested fields (``K = len(fields)`` when every count
            is 1). A ``count`` of 0 (the PointField default that publishers sometimes forget
            to set) is read as 1. A single string is one field name.
        skip_nans: drop the points where any requested ``x``, ``y`` or ``z`` column is NaN or
            +-inf. Clouds with ``is_dense = False`` (organised clouds with empty returns, e.g.
            Ouster and most drivers' organised output) are the usual case; the check is made
            whatever ``is_dense`` says, since publishers often set it wrongly. It has no effect
            when no coordinate field is requested. With ``skip_nans=False`` every point is
            kept, NaN included, in row-major (row, column) order.
        dtype: floating output dtype. Integer fields are converted (float32 holds integers
            exactly up to 2**24; ask for float64 for large uint32/int32 values).

    Returns:
        (N, K) array of ``dtype``, a fresh C-contiguous array that does not share memory with
        the message. ``N = width * height`` before NaN skipping; an empty cloud gives (0, K).

    Raises:
        PointCloud2Error: a requested field is missing (the message lists those present), is
            ambiguous (two fields of that name) or has an unknown datatype; a field extends
            beyond ``point_step``; ``row_step < width * point_step``; ``data`` is shorter than
            ``row_step * height`` (truncated) or longer (width/height inconsistent with the
            data). Fields that are not requested are not interpreted, except that a known
            field reaching beyond ``point_step`` is an error.
        ValueError: ``dtype`` is not a floating dtype.
    """
    if isinstance(fields, str):
        fields = (fields,)
    fields = tuple(str(f) for f in fields)
    out_dtype = np.dtype(dtype)
    if out_dtype.kind != "f":
        raise ValueError(f"decode: dtype must be a floating dtype, got {out_dtype}")

    height = _uint(msg, "height")
    width = _uint(msg, "width")
    point_step = _uint(msg, "point_step")
    row_step = _uint(msg, "row_step")
    big_endian = bool(getattr(msg, "is_bigendian", False))
    n_points = height * width

    msg_fields = list(getattr(msg, "fields", None) or [])
    if not msg_fields and n_points == 0:
        # An empty, field-less cloud (the default-constructed message): nothing to decode.
        return np.zeros((0, len(fields)), dtype=out_dtype)

    sdt, columns = _layout(msg, fields, big_endian, point_step)
    n_cols = sum(c for _, c in columns)
    buf = _checked_data(msg, height, width, point_step, row_step)
    if n_points == 0:
        return np.zeros((0, n_cols), dtype=out_dtype)

    # (height, width) read-only structured view: no bytes are copied here.
    view = np.ndarray(shape=(height, width), dtype=sdt, buffer=buf, offset=0,
                      strides=(row_step, point_step))
    view.flags.writeable = False
    out, coord_cols = _columns(view, columns, out_dtype)
    if skip_nans and coord_cols:
        out = _finite_rows(out, coord_cols)
    return out


def _checked_data(msg: Any, height: int, width: int, point_step: int, row_step: int
                  ) -> np.ndarray:
    """The message's data as uint8 bytes, checked against its layout (PointCloud2Error:
    rows shorter than their points, truncated, or longer than width x height says)."""
    if row_step < width * point_step:
        raise PointCloud2Error(
            f"PointCloud2 row_step {row_step} < width * point_step = {width} * {point_step}")
    buf = _as_uint8(msg.data)
    expected = row_step * height
    if buf.size < expected:
        raise PointCloud2Error(
            f"PointCloud2 data is truncated: {buf.size} bytes, expected row_step * height = "
            f"{row_step} * {height} = {expected}")
    if buf.size > expected:
        raise PointCloud2Error(
            f"PointCloud2 width/height inconsistent with data: {buf.size} bytes, but "
            f"row_step * height = {row_step} * {height} = {expected} "
            f"(width {width}, point_step {point_step})")
    return buf


def _columns(view: np.ndarray, columns: Sequence[Tuple[str, int]], out_dtype: np.dtype
             ) -> Tuple[np.ndarray, List[int]]:
    """(height, width) structured view -> ((N, K) array of the requested fields' columns, the
    column indices of x / y / z)."""
    height, width = view.shape
    n_cols = sum(c for _, c in columns)
    out = np.empty((height, width, n_cols), dtype=out_dtype)
    coord_cols: List[int] = []
    col = 0
    for name, count in columns:
        src = view[name]
        if count == 1:
            out[:, :, col] = src
        else:
            out[:, :, col:col + count] = src
        if name in _COORDS:
            coord_cols.extend(range(col, col + count))
        col += count
    return out.reshape(height * width, n_cols), coord_cols


def _finite_rows(out: np.ndarray, coord_cols: Sequence[int]) -> np.ndarray:
    """The rows of ``out`` (N, K) whose coordinate columns are all finite."""
    # Column by column: much faster than isfinite(out).all(axis=1) on a narrow array.
    finite = np.isfinite(out[:, coord_cols[0]])
    for c in coord_cols[1:]:
        finite &= np.isfinite(out[:, c])
    if finite.all():
        return out
    return np.compress(finite, out, axis=0)  # faster than out[finite] for 2-D rows


def decode_xyz(msg: Any, intensity: Union[bool, str] = False, skip_nans: bool = True,
               intensity_field: str = "intensity") -> np.ndarray:
    """Decode x, y, z (and optionally intensity) as float32.

    Args:
        msg: a PointCloud2 with x, y and z fields (any datatypes).
        intensity: False -> (N, 3) x, y, z. True -> (N, 4) x, y, z, intensity; a
            :class:`PointCloud2Error` if the cloud has no ``intensity_field``. ``"auto"`` ->
            (N, 4) when the cloud has ``intensity_field``, otherwise (N, 3): check
            ``result.shape[1]``. Intensity is never invented (no zero filling).
        skip_nans: as in :func:`decode` (only x, y, z are checked; NaN intensity is kept).
        intensity_field: name of the intensity field (e.g. ``"reflectivity"`` for Ouster).

    Returns:
        (N, 3) or (N, 4) float32.
    """
    if intensity == "auto":
        want = intensity_field in field_names(msg)
    elif isinstance(intensity, (bool, np.bool_)):
        want = bool(intensity)
    else:
        raise ValueError(f"decode_xyz: intensity must be True, False or 'auto', got {intensity!r}")
    names = _COORDS + ((intensity_field,) if want else ())
    return decode(msg, names, skip_nans=skip_nans, dtype=np.float32)


# --------------------------------------------------------------------------------------------
# Per-point times (real drivers)
# --------------------------------------------------------------------------------------------

#: Per-point time fields of common drivers, in the order they are looked for:
#: name -> (seconds per unit, absolute). Relative times are offsets from the header stamp.
TIME_FIELDS: Dict[str, Tuple[float, bool]] = {
    "time": (1.0, False),          # Velodyne (velodyne_pointcloud): float32 s from the stamp
    "t": (1e-9, False),            # Ouster: uint32 ns from the stamp (the scan's start)
    "offset_time": (1e-9, False),  # Livox: uint32 ns from the stamp
    "timestamp": (1.0, True),      # Hesai / Robosense: float64 absolute s
}
#: Relative per-point times outside +-this many seconds of the stamp are not believed.
MAX_POINT_TIME_S = 1.0


class DecodedScan:
    """A decoded cloud: x, y, z and, where the driver sent them, per-point times.

    Attributes:
        xyz: (N, 3) float32 points (NaN rows dropped).
        times: (N,) float64 seconds from the header stamp, or None (no time field, or times
            that cannot be believed: see ``note``).
        time_field: the field the times came from ("" if none).
        note: why times present in the cloud were not used ("" otherwise).
    """

    __slots__ = ("xyz", "times", "time_field", "note")

    def __init__(self, xyz: np.ndarray, times: Optional[np.ndarray], time_field: str = "",
                 note: str = ""):
        self.xyz, self.times, self.time_field, self.note = xyz, times, time_field, note


def decode_scan(msg: Any) -> DecodedScan:
    """x, y, z and the per-point times of a LiDAR driver's cloud (any layout :func:`decode`
    reads: organised clouds with NaN padding, ``ring`` fields, any intensity type).

    Times (``TIME_FIELDS``): Velodyne ``time`` (s, relative), Ouster ``t`` (ns, relative),
    Livox ``offset_time`` (ns, relative), Hesai ``timestamp`` (s, absolute: the header stamp
    is subtracted). Non-finite or implausible times (beyond +-``MAX_POINT_TIME_S`` of the
    stamp) are dropped for the whole scan, with a ``note`` saying why; the points are kept.

    Raises:
        PointCloud2Error: as :func:`decode` (missing x / y / z, truncated data, ...).
    """
    present = field_names(msg)
    tfield = next((f for f in TIME_FIELDS if f in present), "")
    if not tfield:
        return DecodedScan(decode(msg, _COORDS, dtype=np.float32), None)
    scale, absolute = TIME_FIELDS[tfield]
    try:
        arr = decode(msg, _COORDS + (tfield,), dtype=np.float64)
    except PointCloud2Error as exc:  # an odd time field (e.g. count 2): read the points only
        return DecodedScan(decode(msg, _COORDS, dtype=np.float32), None, tfield,
                           f"time field {tfield!r} unreadable: {exc}")
    xyz = arr[:, :3].astype(np.float32)
    t = arr[:, 3] * scale
    if absolute:
        t = t - stamp_to_ns(msg.header.stamp) * 1e-9
    note = ""
    if len(t) and not np.isfinite(t).all():
        note = f"non-finite values in time field {tfield!r}"
    elif len(t) and np.abs(t).max() > MAX_POINT_TIME_S:
        note = (f"time field {tfield!r} spans {t.min():+.3f} .. {t.max():+.3f} s around the "
                f"stamp (beyond +-{MAX_POINT_TIME_S:g} s): not used")
    return DecodedScan(xyz, None if note else t, tfield, note)


# --------------------------------------------------------------------------------------------
# Encoding
# --------------------------------------------------------------------------------------------

def _is_rosbags_class(msg_cls: type) -> bool:
    return hasattr(msg_cls, "__msgtype__") and hasattr(msg_cls, "__dataclass_fields__")


def _rosbags_classes(msg_cls: type, typestore: Any) -> Tuple[type, type, type]:
    """(PointField, Header, Time) classes that belong with a rosbags PointCloud2 class."""
    wanted = ("sensor_msgs/msg/PointField", "std_msgs/msg/Header", "builtin_interfaces/msg/Time")
    if typestore is not None:
        try:
            return tuple(typestore.types[w] for w in wanted)  # type: ignore[return-value]
        except KeyError as exc:
            raise ValueError(f"encode: the typestore has no {exc.args[0]}") from None
    module = sys.modules.get(msg_cls.__module__)
    found = [getattr(module, w.replace("/", "__"), None) for w in wanted]
    if any(c is None for c in found):
        raise ValueError(
            f"encode: cannot find PointField/Header/Time next to {msg_cls.__module__}; "
            "pass typestore=<the rosbags typestore the class came from>")
    return tuple(found)  # type: ignore[return-value]


def encode(points: np.ndarray, frame_id: str = "", stamp: Any = 0,
           fields: Optional[Sequence[str]] = None, msg_cls: Optional[type] = None,
           typestore: Any = None) -> Any:
    """Build an unorganised PointCloud2 (height 1) from an (N, K) array.

    Every field is FLOAT32, count 1, packed little-endian at offsets 0, 4, 8, ...
    (``point_step = 4 K``, ``row_step = point_step * N``). ``is_dense`` is True exactly when
    every value is finite (NaN rows are kept, and then the cloud is marked not dense).

    Args:
        points: (N, K) array of numbers (converted to float32; not modified, not shared).
        frame_id: header.frame_id.
        stamp: integer nanoseconds, or any stamp :func:`stamp_to_ns` accepts (e.g. the
            ``header.stamp`` of the input scan).
        fields: K field names; default ``("x", "y", "z")`` for K = 3 and
            ``("x", "y", "z", "intensity")`` for K = 4 (required otherwise).
        msg_cls: the PointCloud2 class to instantiate: rclpy's ``sensor_msgs.msg.PointCloud2``
            (the default, imported lazily) or a rosbags class
            (``typestore.types['sensor_msgs/msg/PointCloud2']``), whose PointField, Header and
            Time classes are taken from ``typestore`` if given, else from the class's module.
        typestore: optional rosbags typestore (only used with a rosbags ``msg_cls``).

    Returns:
        a PointCloud2 instance of ``msg_cls`` (rclpy: ``data`` is ``array.array('B')``;
        rosbags: ``data`` is a uint8 numpy array).
    """
    pts = np.asarray(points)
    fields = _encode_fields(pts, fields)
    n, k = pts.shape
    sec, nanosec = ns_to_sec_nanosec(stamp_to_ns(stamp))

    # A fresh little-endian float32 copy: the message never shares memory with `points`.
    packed = np.array(pts, dtype="<f4", order="C", copy=True)
    is_dense = bool(np.isfinite(packed).all())
    point_step = 4 * k
    layout = dict(height=1, width=int(n), is_bigendian=False, point_step=point_step,
                  row_step=point_step * int(n), is_dense=is_dense)

    if msg_cls is None:
        try:
            from sensor_msgs.msg import PointCloud2 as msg_cls  # type: ignore[no-redef]
        except ImportError as exc:
            raise ImportError(
                "encode: rclpy's sensor_msgs is not installed; pass msg_cls=<a rosbags "
                "PointCloud2 class>") from exc

    if _is_rosbags_class(msg_cls):
        PointField, Header, Time = _rosbags_classes(msg_cls, typestore)
        pfields = [PointField(name=f, offset=4 * i, datatype=_FLOAT32, count=1)
                   for i, f in enumerate(fields)]
        header = Header(stamp=Time(sec=sec, nanosec=nanosec), frame_id=str(frame_id))
        return msg_cls(header=header, fields=pfields, data=packed.reshape(-1).view(np.uint8),
                       **layout)
    return _rclpy_cloud(msg_cls, fields, packed, layout, str(frame_id), sec, nanosec)


def _encode_fields(pts: np.ndarray, fields: Optional[Sequence[str]]) -> Tuple[str, ...]:
    """Check ``encode``'s points (N, K) -> its K field names (the defaults for K = 3, 4)."""
    if pts.ndim != 2:
        raise ValueError(f"encode: points must be (N, K), got shape {pts.shape}")
    if pts.dtype.kind not in "fiub":
        raise ValueError(f"encode: points must be numeric, got dtype {pts.dtype}")
    k = pts.shape[1]
    if fields is None:
        defaults = {3: ("x", "y", "z"), 4: ("x", "y", "z", "intensity")}
        if k not in defaults:
            raise ValueError(f"encode: points have {k} columns; pass fields= with {k} names")
        fields = defaults[k]
    if isinstance(fields, str):
        fields = (fields,)
    fields = tuple(str(f) for f in fields)
    if len(fields) != k:
        raise ValueError(f"encode: {len(fields)} field names for {k} columns")
    if k == 0:
        raise ValueError("encode: points need at least one column")
    if any(not f for f in fields) or len(set(fields)) != k:
        raise ValueError(f"encode: field names must be non-empty and unique: {fields}")
    return fields


def _rclpy_cloud(msg_cls: type, fields: Sequence[str], packed: np.ndarray, layout: dict,
                 frame_id: str, sec: int, nanosec: int) -> Any:
    """An rclpy (or any rosidl-generated) PointCloud2 of ``packed`` (N, K) float32."""
    import array
    import importlib
    pkg = importlib.import_module(msg_cls.__module__.rsplit(".", 1)[0])
    PointField = getattr(pkg, "PointField", None)
    if PointField is None:
        from sensor_msgs.msg import PointField  # type: ignore[no-redef]
    msg = msg_cls()
    msg.header.frame_id = frame_id
    msg.header.stamp.sec = sec
    msg.header.stamp.nanosec = nanosec
    msg.fields = [PointField(name=f, offset=4 * i, datatype=_FLOAT32, count=1)
                  for i, f in enumerate(fields)]
    for key, value in layout.items():
        setattr(msg, key, value)
    data = array.array("B")
    data.frombytes(packed.tobytes())
    msg.data = data
    return msg
