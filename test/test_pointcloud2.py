"""Tests of regformer_ros.ros.pointcloud2 on real rclpy and rosbags PointCloud2 messages.

Test clouds are packed point by point with ``struct`` (independent of the numpy views the
decoder uses), with padding bytes filled with 0xFF (a NaN pattern for floats) so that a decoder
reading padding would be caught.
"""
from __future__ import annotations

import array
import struct
import subprocess
import sys
import textwrap
from types import SimpleNamespace

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from rclpy.serialization import deserialize_message, serialize_message
from rosbags.typesys import Stores, get_typestore
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from regformer_ros.ros.pointcloud2 import (
    PointCloud2Error,
    decode,
    decode_scan,
    decode_xyz,
    encode,
    field_names,
)
from regformer_ros.ros.msgconv import ns_to_sec_nanosec, stamp_to_ns

TS = get_typestore(Stores.ROS2_JAZZY)
RB_CLOUD = TS.types["sensor_msgs/msg/PointCloud2"]
RB_FIELD = TS.types["sensor_msgs/msg/PointField"]
RB_HEADER = TS.types["std_msgs/msg/Header"]
RB_TIME = TS.types["builtin_interfaces/msg/Time"]

INT8, UINT8, INT16, UINT16, INT32, UINT32, FLOAT32, FLOAT64 = range(1, 9)
_STRUCT = {INT8: "b", UINT8: "B", INT16: "h", UINT16: "H", INT32: "i", UINT32: "I",
           FLOAT32: "f", FLOAT64: "d"}
PAD = 0xFF


def pack(layout, values, height, width, point_step, row_step=None, big_endian=False):
    """Pack a cloud with struct.

    layout: list of (name, offset, datatype, count); values: {name: (N,) or (N, count)} with
    N = height * width in row-major order. Returns bytes of length row_step * height.
    """
    row_step = width * point_step if row_step is None else row_step
    buf = bytearray([PAD]) * (row_step * height)
    order = ">" if big_endian else "<"
    if height * width == 0:
        return bytes(buf)
    for name, offset, datatype, count in layout:
        vals = np.asarray(values[name]).reshape(height * width, max(count, 1))
        fmt = order + _STRUCT[datatype] * max(count, 1)
        for i in range(height * width):
            r, c = divmod(i, width)
            py = [v.item() for v in vals[i]]
            struct.pack_into(fmt, buf, r * row_step + c * point_step + offset, *py)
    return bytes(buf)


def rclpy_cloud(layout, values, height, width, point_step, row_step=None, big_endian=False,
                is_dense=False, data=None):
    """A real rclpy sensor_msgs/PointCloud2."""
    row_step = width * point_step if row_step is None else row_step
    msg = PointCloud2()
    msg.header = Header(frame_id="lidar", stamp=Time(sec=12, nanosec=345))
    msg.height, msg.width = height, width
    msg.fields = [PointField(name=n, offset=o, datatype=d, count=c) for n, o, d, c in layout]
    msg.is_bigendian = big_endian
    msg.point_step, msg.row_step = point_step, row_step
    if data is None:
        data = pack(layout, values, height, width, point_step, row_step, big_endian)
    msg.data = array.array("B", data)
    msg.is_dense = is_dense
    return msg


def rosbags_cloud(layout, values, height, width, point_step, row_step=None, big_endian=False):
    """A real rosbags sensor_msgs/PointCloud2 (data as a uint8 numpy array)."""
    row_step = width * point_step if row_step is None else row_step
    data = pack(layout, values, height, width, point_step, row_step, big_endian)
    return RB_CLOUD(
        header=RB_HEADER(stamp=RB_TIME(sec=12, nanosec=345), frame_id="lidar"),
        height=height, width=width,
        fields=[RB_FIELD(name=n, offset=o, datatype=d, count=c) for n, o, d, c in layout],
        is_bigendian=big_endian, point_step=point_step, row_step=row_step,
        data=np.frombuffer(data, dtype=np.uint8).copy(), is_dense=False)


XYZ = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1)]


def xyz_values(n, seed=0):
    rng = np.random.default_rng(seed)
    pts = rng.uniform(-50, 50, size=(n, 3)).astype(np.float32)
    return pts, {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}


# --- round trips ------------------------------------------------------------------------------

def test_xyz_float32_round_trip_keeps_nan_rclpy():
    pts, _ = xyz_values(50)
    pts[[3, 17]] = np.nan
    pts[20, 1] = np.inf
    msg = encode(pts, frame_id="velodyne", stamp=1_700_000_000_123_456_789)
    assert isinstance(msg, PointCloud2)
    assert field_names(msg) == ("x", "y", "z")
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 50, 12, 600)
    assert msg.is_dense is False and msg.is_bigendian is False
    assert msg.header.frame_id == "velodyne"
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1_700_000_000, 123_456_789)
    # through the real CDR serialisation
    back = deserialize_message(serialize_message(msg), PointCloud2)
    out = decode(back, skip_nans=False)
    assert out.dtype == np.float32 and out.shape == (50, 3)
    np.testing.assert_array_equal(out, pts)  # NaN positions compare equal
    kept = decode(back)
    assert kept.shape == (47, 3)
    np.testing.assert_array_equal(kept, np.delete(pts, [3, 17, 20], axis=0))


def test_encode_dense_flag_and_intensity_default_fields():
    pts = np.arange(20, dtype=np.float64).reshape(5, 4)
    msg = encode(pts)
    assert field_names(msg) == ("x", "y", "z", "intensity")
    assert msg.is_dense is True
    assert [f.offset for f in msg.fields] == [0, 4, 8, 12]
    assert all(f.datatype == FLOAT32 and f.count == 1 for f in msg.fields)
    np.testing.assert_array_equal(decode_xyz(msg, intensity=True), pts.astype(np.float32))
    custom = encode(pts[:, :2], fields=("a", "b"))
    np.testing.assert_array_equal(decode(custom, ("b", "a")), pts[:, [1, 0]])


def test_round_trip_rosbags_messages_through_cdr():
    pts, _ = xyz_values(40, seed=1)
    pts = np.concatenate([pts, np.linspace(0, 1, 40, dtype=np.float32)[:, None]], axis=1)
    pts[5, 2] = np.nan
    msg = encode(pts, frame_id="os_lidar", stamp=RB_TIME(sec=3, nanosec=7), msg_cls=RB_CLOUD)
    assert isinstance(msg, RB_CLOUD)
    assert isinstance(msg.data, np.ndarray) and msg.data.dtype == np.uint8
    assert msg.header.frame_id == "os_lidar" and stamp_to_ns(msg.header.stamp) == 3_000_000_007
    assert msg.is_dense is False
    raw = TS.serialize_cdr(msg, RB_CLOUD.__msgtype__)
    back = TS.deserialize_cdr(raw, RB_CLOUD.__msgtype__)
    np.testing.assert_array_equal(decode_xyz(back, intensity=True, skip_nans=False), pts)
    np.testing.assert_array_equal(decode_xyz(back), np.delete(pts[:, :3], 5, axis=0))
    # an explicit typestore gives the same message
    again = encode(pts, "os_lidar", 3_000_000_007, msg_cls=RB_CLOUD, typestore=TS)
    assert bytes(again.data) == bytes(msg.data)


def test_encode_copies_points():
    pts = np.ones((4, 3), dtype="<f4")
    msg = encode(pts, msg_cls=RB_CLOUD)
    pts[:] = 7
    np.testing.assert_array_equal(decode(msg), np.ones((4, 3)))


def test_encode_rejects_bad_input():
    with pytest.raises(ValueError, match="fields="):
        encode(np.zeros((3, 5)))
    with pytest.raises(ValueError, match=r"\(N, K\)"):
        encode(np.zeros(3))
    with pytest.raises(ValueError, match="unique"):
        encode(np.zeros((3, 2)), fields=("x", "x"))
    with pytest.raises(ValueError, match="2 field names for 3 columns"):
        encode(np.zeros((3, 3)), fields=("x", "y"))


# --- decoding cases ---------------------------------------------------------------------------

def test_field_subsets_and_order():
    n = 12
    pts, vals = xyz_values(n)
    vals["intensity"] = np.arange(n, dtype=np.float32)
    layout = XYZ + [("intensity", 12, FLOAT32, 1)]
    msg = rclpy_cloud(layout, vals, 1, n, 16)
    np.testing.assert_array_equal(decode(msg, ("z", "x")), pts[:, [2, 0]])
    np.testing.assert_array_equal(decode(msg, "intensity")[:, 0], vals["intensity"])
    np.testing.assert_array_equal(decode(msg, ("intensity", "y")),
                                  np.stack([vals["intensity"], pts[:, 1]], axis=1))
    assert decode(msg, ()).shape == (n, 0)


def test_skip_nan_rows_when_not_dense():
    n = 10
    pts, vals = xyz_values(n)
    pts[1, 0] = np.nan
    pts[4, 1] = np.nan
    pts[6, 2] = np.inf
    pts[8, 0] = -np.inf
    vals = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2],
            "intensity": np.where(np.arange(n) == 2, np.nan, 1.0).astype(np.float32)}
    msg = rclpy_cloud(XYZ + [("intensity", 12, FLOAT32, 1)], vals, 1, n, 16, is_dense=False)
    good = [0, 2, 3, 5, 7, 9]
    np.testing.assert_array_equal(decode(msg), pts[good])
    # a NaN intensity does not drop the point: only coordinates are checked
    out = decode_xyz(msg, intensity=True)
    assert out.shape == (6, 4) and np.isnan(out[1, 3])
    # the check does not trust is_dense
    msg.is_dense = True
    assert decode(msg).shape == (6, 3)
    # without coordinates, nothing is skipped
    assert decode(msg, ("intensity",)).shape == (n, 1)
    full = decode(msg, skip_nans=False)
    np.testing.assert_array_equal(full, pts)


def test_organised_cloud_row_major():
    h, w = 4, 5
    pts, vals = xyz_values(h * w)
    pts[7] = np.nan  # an empty return, as in organised Ouster clouds
    vals = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    for msg in (rclpy_cloud(XYZ, vals, h, w, 12), rosbags_cloud(XYZ, vals, h, w, 12)):
        full = decode(msg, skip_nans=False)
        assert full.shape == (h * w, 3)
        np.testing.assert_array_equal(full, pts)
        np.testing.assert_array_equal(full.reshape(h, w, 3)[1, 2], pts[7])
        np.testing.assert_array_equal(decode(msg), np.delete(pts, 7, axis=0))


def test_mixed_field_types_all_datatypes():
    n = 6
    vals = {
        "x": np.linspace(-1, 1, n).astype(np.float32),
        "y": np.linspace(2, 3, n).astype(np.float32),
        "z": np.linspace(-3, 0, n).astype(np.float32),
        "range": np.array([0.1, 1e-9, 12345.678901234, 2.0, 3.0, 4.0]),  # float64
        "ret": np.array([0, 1, 2, 3, 254, 255], dtype=np.uint8),
        "ring": np.array([0, 1, 63, 127, 1000, 65535], dtype=np.uint16),
        "time": np.array([0, 1e-5, 2e-5, 0.05, 0.099, 0.1], dtype=np.float32),
        "i8": np.array([-128, -1, 0, 1, 2, 127], dtype=np.int8),
        "i16": np.array([-32768, -5, 0, 5, 6, 32767], dtype=np.int16),
        "i32": np.array([-2**31, -7, 0, 7, 8, 2**31 - 1], dtype=np.int32),
        "u32": np.array([0, 1, 2, 3, 4_000_000_000, 2**32 - 1], dtype=np.uint32),
    }
    layout = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("z", 8, FLOAT32, 1),
              ("range", 12, FLOAT64, 1), ("ret", 20, UINT8, 1), ("ring", 22, UINT16, 1),
              ("time", 24, FLOAT32, 1), ("i8", 28, INT8, 1), ("i16", 30, INT16, 1),
              ("i32", 32, INT32, 1), ("u32", 36, UINT32, 1)]
    msg = rclpy_cloud(layout, vals, 1, n, 40)
    names = [f[0] for f in layout]
    out = decode(msg, names, dtype=np.float64)
    assert out.dtype == np.float64 and out.shape == (n, len(names))
    for j, name in enumerate(names):
        np.testing.assert_array_equal(out[:, j], vals[name].astype(np.float64), err_msg=name)
    out32 = decode(msg, ("ring", "time", "ret"))
    assert out32.dtype == np.float32
    np.testing.assert_array_equal(out32[:, 0], vals["ring"].astype(np.float32))
    np.testing.assert_array_equal(out32[:, 1], vals["time"])


def test_fields_with_count_become_extra_columns():
    n = 5
    pts, vals = xyz_values(n)
    vals["normal"] = np.arange(n * 3, dtype=np.float32).reshape(n, 3) / 10
    vals["rgba"] = np.arange(n * 4, dtype=np.uint8).reshape(n, 4) * 3
    layout = XYZ + [("normal", 12, FLOAT32, 3), ("rgba", 24, UINT8, 4)]
    msg = rclpy_cloud(layout, vals, 1, n, 28)
    out = decode(msg, ("x", "normal", "rgba", "z"))
    assert out.shape == (n, 1 + 3 + 4 + 1)
    np.testing.assert_array_equal(out[:, 0], pts[:, 0])
    np.testing.assert_array_equal(out[:, 1:4], vals["normal"])
    np.testing.assert_array_equal(out[:, 4:8], vals["rgba"].astype(np.float32))
    np.testing.assert_array_equal(out[:, 8], pts[:, 2])
    # count 0 (the PointField default) is read as 1
    msg0 = rclpy_cloud([(n_, o, d, 0) for n_, o, d, _ in XYZ], vals, 1, n, 12)
    np.testing.assert_array_equal(decode(msg0), pts)


def test_velodyne_32_byte_padding():
    n = 16
    pts, vals = xyz_values(n)
    vals["intensity"] = np.arange(n, dtype=np.float32) * 2
    vals["ring"] = (np.arange(n) % 16).astype(np.uint16)
    vals["time"] = np.linspace(0, 0.1, n, dtype=np.float32)
    layout = XYZ + [("intensity", 16, FLOAT32, 1), ("ring", 20, UINT16, 1),
                    ("time", 24, FLOAT32, 1)]  # bytes 12-15, 22-23 and 28-31 are padding
    for msg in (rclpy_cloud(layout, vals, 1, n, 32), rosbags_cloud(layout, vals, 1, n, 32)):
        np.testing.assert_array_equal(decode(msg), pts)
        out = decode_xyz(msg, intensity=True)
        np.testing.assert_array_equal(out[:, 3], vals["intensity"])
        rt = decode(msg, ("ring", "time"))
        np.testing.assert_array_equal(rt[:, 0], vals["ring"])
        np.testing.assert_array_equal(rt[:, 1], vals["time"])


def test_ouster_48_byte_layout_organised():
    h, w = 4, 8
    n = h * w
    pts, vals = xyz_values(n)
    pts[::5] = 0.0  # Ouster marks empty returns as zeros
    vals = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2],
            "intensity": np.arange(n, dtype=np.float32),
            "t": np.arange(n, dtype=np.uint32) * 48_828,
            "reflectivity": np.arange(n, dtype=np.uint16) * 7,
            "ring": np.repeat(np.arange(h, dtype=np.uint16), w),
            "ambient": np.full(n, 300, dtype=np.uint16),
            "range": np.arange(n, dtype=np.uint32) * 1000}
    layout = XYZ + [("intensity", 16, FLOAT32, 1), ("t", 20, UINT32, 1),
                    ("reflectivity", 24, UINT16, 1), ("ring", 26, UINT16, 1),
                    ("ambient", 28, UINT16, 1), ("range", 32, UINT32, 1)]
    msg = rclpy_cloud(layout, vals, h, w, 48)
    np.testing.assert_array_equal(decode(msg), pts)
    out = decode(msg, ("ring", "t", "range"), dtype=np.float64)
    np.testing.assert_array_equal(out[:, 0], vals["ring"])
    np.testing.assert_array_equal(out[:, 1], vals["t"])
    np.testing.assert_array_equal(out[:, 2], vals["range"])
    refl = decode_xyz(msg, intensity=True, intensity_field="reflectivity")
    np.testing.assert_array_equal(refl[:, 3], vals["reflectivity"])


def test_non_standard_point_step_unaligned():
    n = 9
    pts, vals = xyz_values(n)
    vals["flag"] = np.arange(n, dtype=np.uint8)
    # 13-byte points: every other point's floats are unaligned
    msg = rclpy_cloud(XYZ + [("flag", 12, UINT8, 1)], vals, 1, n, 13)
    np.testing.assert_array_equal(decode(msg), pts)
    np.testing.assert_array_equal(decode(msg, "flag")[:, 0], vals["flag"])
    # odd offsets inside a 15-byte point, in a non-xyz order
    layout = [("flag", 0, UINT8, 1), ("z", 1, FLOAT32, 1), ("x", 5, FLOAT32, 1),
              ("y", 9, FLOAT32, 1)]
    msg = rclpy_cloud(layout, vals, 1, n, 15)
    np.testing.assert_array_equal(decode(msg), pts)


def test_row_step_padding():
    h, w = 3, 4
    pts, vals = xyz_values(h * w)
    vals["intensity"] = np.arange(h * w, dtype=np.float32)
    layout = XYZ + [("intensity", 12, FLOAT32, 1)]
    for msg in (rclpy_cloud(layout, vals, h, w, 16, row_step=w * 16 + 20),
                rosbags_cloud(layout, vals, h, w, 16, row_step=w * 16 + 20)):
        out = decode_xyz(msg, intensity=True)
        np.testing.assert_array_equal(out[:, :3], pts)
        np.testing.assert_array_equal(out[:, 3], vals["intensity"])
    # padded rows with an odd row_step
    msg = rclpy_cloud(XYZ, vals, h, w, 12, row_step=w * 12 + 3)
    np.testing.assert_array_equal(decode(msg), pts)


def test_big_endian():
    n = 7
    pts, vals = xyz_values(n)
    vals["ring"] = np.arange(n, dtype=np.uint16) + 256
    vals["stamp"] = np.linspace(1e9, 1e9 + 1, n)
    vals["i32"] = np.arange(n, dtype=np.int32) - 3
    layout = XYZ + [("ring", 12, UINT16, 1), ("stamp", 16, FLOAT64, 1), ("i32", 24, INT32, 1)]
    for msg in (rclpy_cloud(layout, vals, 1, n, 28, big_endian=True),
                rosbags_cloud(layout, vals, 1, n, 28, big_endian=True)):
        np.testing.assert_array_equal(decode(msg), pts)
        out = decode(msg, ("ring", "stamp", "i32"), dtype=np.float64)
        np.testing.assert_array_equal(out[:, 0], vals["ring"])
        np.testing.assert_array_equal(out[:, 1], vals["stamp"])
        np.testing.assert_array_equal(out[:, 2], vals["i32"])
    # the same bytes read as little-endian would differ: the flag matters
    msg = rclpy_cloud(XYZ, vals, 1, n, 12, big_endian=True)
    msg.is_bigendian = False
    assert not np.array_equal(decode(msg, skip_nans=False), pts)


def test_empty_clouds():
    assert decode(PointCloud2()).shape == (0, 3)  # default message: no fields at all
    assert decode_xyz(PointCloud2(), intensity=True).shape == (0, 4)
    layout = XYZ + [("intensity", 12, FLOAT32, 1), ("normal", 16, FLOAT32, 3)]
    for msg in (rclpy_cloud(layout, {}, 1, 0, 28), rosbags_cloud(layout, {}, 1, 0, 28),
                rclpy_cloud(layout, {}, 0, 64, 28)):
        out = decode(msg)
        assert out.shape == (0, 3) and out.dtype == np.float32
        assert decode_xyz(msg, intensity=True).shape == (0, 4)
        assert decode(msg, ("x", "normal")).shape == (0, 4)
    empty = encode(np.zeros((0, 3)))
    assert empty.width == 0 and len(empty.data) == 0 and empty.is_dense is True
    assert decode(empty).shape == (0, 3)
    assert decode(encode(np.zeros((0, 4)), msg_cls=RB_CLOUD), ("x", "intensity")).shape == (0, 2)


def test_missing_xyz_field_is_a_clear_error():
    n = 3
    _, vals = xyz_values(n)
    vals["intensity"] = np.ones(n, dtype=np.float32)
    layout = [("x", 0, FLOAT32, 1), ("y", 4, FLOAT32, 1), ("intensity", 8, FLOAT32, 1)]
    msg = rclpy_cloud(layout, vals, 1, n, 12)
    with pytest.raises(PointCloud2Error, match=r"no field 'z' \(fields present: 'x', 'y', "
                                               r"'intensity'\)"):
        decode(msg)
    with pytest.raises(PointCloud2Error, match="no field 'z'"):
        decode_xyz(rosbags_cloud(layout, vals, 1, n, 12))
    assert issubclass(PointCloud2Error, ValueError)
    # intensity=True on a cloud without intensity is an error; "auto" falls back to xyz
    xyz_msg = rclpy_cloud(XYZ, vals, 1, n, 12)
    with pytest.raises(PointCloud2Error, match="no field 'intensity'"):
        decode_xyz(xyz_msg, intensity=True)
    assert decode_xyz(xyz_msg, intensity="auto").shape == (n, 3)
    assert decode_xyz(rclpy_cloud(XYZ + [("intensity", 12, FLOAT32, 1)], vals, 1, n, 16),
                      intensity="auto").shape == (n, 4)
    with pytest.raises(ValueError, match="intensity must be"):
        decode_xyz(xyz_msg, intensity="yes")


def test_float64_xyz():
    n = 8
    rng = np.random.default_rng(3)
    pts = rng.uniform(-1e5, 1e5, size=(n, 3))  # float64, more digits than float32 holds
    pts[2, 1] = np.nan
    vals = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    layout = [("x", 0, FLOAT64, 1), ("y", 8, FLOAT64, 1), ("z", 16, FLOAT64, 1)]
    msg = rclpy_cloud(layout, vals, 1, n, 32)
    out64 = decode(msg, dtype=np.float64, skip_nans=False)
    np.testing.assert_array_equal(out64, pts)
    out32 = decode(msg)
    assert out32.dtype == np.float32 and out32.shape == (n - 1, 3)
    np.testing.assert_array_equal(out32, np.delete(pts, 2, axis=0).astype(np.float32))
    with pytest.raises(ValueError, match="floating"):
        decode(msg, dtype=np.int32)


@pytest.mark.parametrize("kind", ["rclpy", "rosbags", "bytes"])
def test_decoding_does_not_modify_or_alias_the_buffer(kind):
    n = 20
    pts, vals = xyz_values(n)
    pts[4] = np.nan
    vals = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2]}
    if kind == "rosbags":
        msg = rosbags_cloud(XYZ, vals, 1, n, 12)
    else:
        msg = rclpy_cloud(XYZ, vals, 1, n, 12)
        if kind == "bytes":  # a duck-typed message holding plain bytes
            msg = SimpleNamespace(**{k: getattr(msg, k) for k in (
                "height", "width", "fields", "is_bigendian", "point_step", "row_step",
                "is_dense")}, data=bytes(msg.data))
    before = bytes(msg.data)
    for skip in (True, False):
        out = decode(msg, skip_nans=skip)
        assert bytes(msg.data) == before
        assert out.flags.writeable and out.flags.c_contiguous
        assert not np.shares_memory(out, np.frombuffer(msg.data, dtype=np.uint8))
        out[:] = 123.0  # writing the result must not reach the message
        assert bytes(msg.data) == before
    np.testing.assert_array_equal(decode(msg, skip_nans=False), pts)


def test_data_as_list_of_ints():
    n = 4
    pts, vals = xyz_values(n)
    msg = rclpy_cloud(XYZ, vals, 1, n, 12)
    duck = SimpleNamespace(height=1, width=n, fields=msg.fields, is_bigendian=False,
                           point_step=12, row_step=12 * n, is_dense=True, data=list(msg.data))
    np.testing.assert_array_equal(decode(duck), pts)
    duck.data = [300] + duck.data[1:]
    with pytest.raises(PointCloud2Error, match=r"outside \[0, 255\]"):
        decode(duck)


# --- layout errors ----------------------------------------------------------------------------

def _good(n=4):
    _, vals = xyz_values(n)
    return rclpy_cloud(XYZ, vals, 1, n, 12), vals


def test_point_step_smaller_than_fields():
    msg, vals = _good()
    msg.fields = msg.fields + [PointField(name="intensity", offset=12, datatype=FLOAT32, count=1)]
    with pytest.raises(PointCloud2Error, match=r"'intensity'.*ends at byte 16, beyond "
                                               r"point_step 12"):
        decode(msg)
    msg, _ = _good()
    msg.fields[2].count = 2  # z now claims bytes 8-15
    with pytest.raises(PointCloud2Error, match="beyond point_step"):
        decode(msg)


def test_truncated_data():
    msg, _ = _good()
    msg.data = msg.data[:-1]
    with pytest.raises(PointCloud2Error, match=r"truncated: 47 bytes, expected .* = 48"):
        decode(msg)


def test_row_step_smaller_than_width_times_point_step():
    msg, _ = _good()
    msg.row_step = 40
    with pytest.raises(PointCloud2Error, match=r"row_step 40 < width \* point_step"):
        decode(msg)


def test_width_height_inconsistent_with_data():
    msg, _ = _good()
    msg.width = 3  # 48 bytes of data for a cloud that claims 3 points
    msg.row_step = 36
    with pytest.raises(PointCloud2Error, match="inconsistent"):
        decode(msg)
    msg, _ = _good()
    msg.height = 2  # two rows claimed, one present
    with pytest.raises(PointCloud2Error, match="truncated"):
        decode(msg)


def test_unknown_datatype():
    msg, _ = _good()
    msg.fields[1].datatype = 9
    with pytest.raises(PointCloud2Error, match=r"'y'.*unknown datatype 9"):
        decode(msg)
    # an unknown datatype on a field that is not requested is left alone
    msg, vals = _good()
    msg.fields = msg.fields + [PointField(name="weird", offset=0, datatype=0, count=1)]
    np.testing.assert_array_equal(decode(msg)[:, 0], vals["x"])


def test_duplicate_field_name():
    msg, _ = _good()
    msg.fields = msg.fields + [PointField(name="x", offset=4, datatype=FLOAT32, count=1)]
    with pytest.raises(PointCloud2Error, match="more than one field named 'x'"):
        decode(msg)


def test_not_a_pointcloud():
    with pytest.raises(PointCloud2Error, match="no 'height'"):
        decode(SimpleNamespace(fields=[]))


# --- stamps and imports -----------------------------------------------------------------------

def test_stamp_to_ns_both_message_kinds():
    import rclpy.time
    ns = 1_700_000_000_000_000_001
    sec, nanosec = ns_to_sec_nanosec(ns)
    assert (sec, nanosec) == (1_700_000_000, 1)
    assert stamp_to_ns(Time(sec=sec, nanosec=nanosec)) == ns
    assert stamp_to_ns(RB_TIME(sec=sec, nanosec=nanosec)) == ns
    assert stamp_to_ns(Header(stamp=Time(sec=sec, nanosec=nanosec))) == ns
    rc = encode(np.zeros((1, 3)), stamp=ns)
    rb = encode(np.zeros((1, 3)), stamp=ns, msg_cls=RB_CLOUD)
    assert stamp_to_ns(rc) == stamp_to_ns(rb) == stamp_to_ns(rb.header.stamp) == ns
    assert stamp_to_ns(rclpy.time.Time(nanoseconds=ns)) == ns
    assert stamp_to_ns(SimpleNamespace(secs=2, nsecs=5)) == 2_000_000_005
    assert stamp_to_ns(np.int64(42)) == 42
    assert ns_to_sec_nanosec(-1) == (-1, 999_999_999)
    with pytest.raises(TypeError):
        stamp_to_ns("yesterday")


def test_imports_and_decodes_without_rclpy():
    code = textwrap.dedent("""
        import sys
        for name in ("rclpy", "sensor_msgs", "std_msgs", "builtin_interfaces"):
            sys.modules[name] = None  # any import of these now fails
        import numpy as np
        from rosbags.typesys import Stores, get_typestore
        from regformer_ros.ros import pointcloud2 as pc2
        cls = get_typestore(Stores.ROS2_JAZZY).types["sensor_msgs/msg/PointCloud2"]
        pts = np.arange(12, dtype=np.float32).reshape(4, 3)
        assert (pc2.decode(pc2.encode(pts, "f", 5, msg_cls=cls)) == pts).all()
        try:
            pc2.encode(pts)
        except ImportError as exc:
            assert "msg_cls" in str(exc)
        else:
            raise AssertionError("encode without rclpy and without msg_cls must fail")
        print("ok")
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"


# --- real drivers' per-point times (decode_scan) ---------------------------------------------

def _drivers():
    """(name, message, expected xyz, expected times in s from the stamp) per driver layout."""
    out = []
    stamp_s = 12 + 345e-9                                   # the helpers' header stamp
    # Velodyne (velodyne_pointcloud): x y z intensity(f32) ring(u16) time(f32 s), 22 bytes
    n = 20
    pts, vals = xyz_values(n, 1)
    t = np.linspace(-0.1, 0.0, n).astype(np.float32)
    vals.update(intensity=np.arange(n, dtype=np.float32), ring=(np.arange(n) % 32).astype(np.uint16),
                time=t)
    layout = XYZ + [("intensity", 12, FLOAT32, 1), ("ring", 16, UINT16, 1),
                    ("time", 18, FLOAT32, 1)]
    out.append(("velodyne", rclpy_cloud(layout, vals, 1, n, 22), pts, t.astype(np.float64)))
    # Ouster: organised 4 x 8, NaN padding for empty returns, t (u32 ns), 48 bytes
    h, w = 4, 8
    pts, vals = xyz_values(h * w, 2)
    pts[3::7] = np.nan
    tns = (np.tile(np.arange(w), h) * 12_500_000).astype(np.uint32)   # 12.5 ms per column
    vals = {"x": pts[:, 0], "y": pts[:, 1], "z": pts[:, 2],
            "intensity": np.arange(h * w, dtype=np.float32), "t": tns,
            "reflectivity": np.arange(h * w, dtype=np.uint16), "ring": np.repeat(np.arange(h), w).astype(np.uint8)}
    layout = XYZ + [("intensity", 16, FLOAT32, 1), ("t", 20, UINT32, 1),
                    ("reflectivity", 24, UINT16, 1), ("ring", 26, UINT8, 1)]
    keep = np.isfinite(pts).all(1)
    out.append(("ouster", rclpy_cloud(layout, vals, h, w, 48), pts[keep],
                tns[keep].astype(np.float64) * 1e-9))
    # Hesai: x y z intensity(f32) timestamp(f64 absolute s) ring(u16), 32 bytes, rosbags
    n = 12
    pts, vals = xyz_values(n, 3)
    rel = np.linspace(0.0, 0.09, n)
    vals.update(intensity=np.ones(n, np.float32), timestamp=stamp_s + rel,
                ring=np.arange(n, dtype=np.uint16))
    layout = XYZ + [("intensity", 12, FLOAT32, 1), ("timestamp", 16, FLOAT64, 1),
                    ("ring", 24, UINT16, 1)]
    out.append(("hesai", rosbags_cloud(layout, vals, 1, n, 32), pts, rel))
    # Livox: offset_time (u32 ns), intensity as uint8, line (u8)
    n = 10
    pts, vals = xyz_values(n, 4)
    ons = (np.arange(n) * 10_000_000).astype(np.uint32)
    vals.update(intensity=np.arange(n, dtype=np.uint8), offset_time=ons, line=np.zeros(n, np.uint8))
    layout = XYZ + [("intensity", 12, UINT8, 1), ("offset_time", 13, UINT32, 1),
                    ("line", 17, UINT8, 1)]
    out.append(("livox", rclpy_cloud(layout, vals, 1, n, 18), pts, ons.astype(np.float64) * 1e-9))
    return out


@pytest.mark.parametrize("k", range(4), ids=["velodyne", "ouster", "hesai", "livox"])
def test_decode_scan_reads_each_drivers_points_and_times(k):
    name, msg, pts, times = _drivers()[k]
    before = bytes(msg.data)
    d = decode_scan(msg)
    np.testing.assert_array_equal(d.xyz, pts)
    assert d.times is not None and d.note == "", d.note
    np.testing.assert_allclose(d.times, times, atol=1e-6)
    assert d.time_field in ("time", "t", "timestamp", "offset_time")
    assert bytes(msg.data) == before                       # the buffer is not modified


def test_decode_scan_without_times_or_with_implausible_ones():
    pts, vals = xyz_values(8)
    d = decode_scan(rclpy_cloud(XYZ, vals, 1, 8, 12))
    np.testing.assert_array_equal(d.xyz, pts)
    assert d.times is None and d.time_field == ""
    vals["time"] = np.full(8, 5.0, np.float32)           # 5 s from the stamp: not a sweep
    d = decode_scan(rclpy_cloud(XYZ + [("time", 12, FLOAT32, 1)], vals, 1, 8, 16))
    assert d.times is None and "beyond" in d.note
    np.testing.assert_array_equal(d.xyz, pts)
    vals["time"] = np.full(8, np.nan, np.float32)
    d = decode_scan(rclpy_cloud(XYZ + [("time", 12, FLOAT32, 1)], vals, 1, 8, 16))
    assert d.times is None and "non-finite" in d.note
