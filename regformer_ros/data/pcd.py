"""PCD (Point Cloud Library) files: a reader for the layouts LiDAR users keep scans in.

    cloud = read_pcd("scan_0001.pcd")      # -> PcdCloud
    cloud.xyz                              # (N, 3) float32
    cloud.fields["intensity"]              # (N,) per-field arrays, as stored

Supported: ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF), any FIELDS / SIZE /
TYPE / COUNT (a field with COUNT > 1, or PCL's ``_`` padding fields, is kept as (N, COUNT) or
skipped). Organised clouds (HEIGHT > 1) are read row by row. Points with a non-finite x, y
or z are kept (cleaning is the pipeline's job, ``registration.pipeline.clean_points``), so a
file's point count is what it says.

Anything that does not parse raises :class:`PcdError` with the file and the reason: a
truncated file, a header that disagrees with itself, a missing x / y / z field.
"""
from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Dict, List, Tuple

import numpy as np

__all__ = ["PcdError", "PcdCloud", "read_pcd", "lzf_decompress", "intensity_0_1"]

_TYPES = {("F", 4): "<f4", ("F", 8): "<f8", ("U", 1): "u1", ("U", 2): "<u2", ("U", 4): "<u4",
          ("U", 8): "<u8", ("I", 1): "i1", ("I", 2): "<i2", ("I", 4): "<i4", ("I", 8): "<i8"}
_MAX_HEADER_BYTES = 1 << 16


class PcdError(ValueError):
    """A PCD file that cannot be read (names the file and the reason)."""


@dataclass
class PcdCloud:
    """One PCD file's points.

    Attributes:
        xyz: (N, 3) float32 x, y, z.
        fields: name -> (N,) array (or (N, COUNT) for COUNT > 1), every named field as stored;
            PCL's ``_`` padding fields are left out.
        width, height: the header's WIDTH and HEIGHT (an organised cloud has HEIGHT > 1).
        viewpoint: the header's 7 VIEWPOINT numbers (tx ty tz qw qx qy qz).
    """

    xyz: np.ndarray
    fields: Dict[str, np.ndarray]
    width: int
    height: int
    viewpoint: Tuple[float, ...]

    def __len__(self) -> int:
        return int(self.xyz.shape[0])


def lzf_decompress(data: bytes, size: int) -> bytes:
    """LZF (liblzf, as PCL writes ``binary_compressed``) -> exactly ``size`` bytes.

    Raises:
        PcdError: corrupt input (a back reference before the start, or a wrong length).
    """
    src = memoryview(data)
    out = bytearray(size)
    i = o = 0
    n = len(src)
    while i < n:
        ctrl = src[i]
        i += 1
        if ctrl < 32:                      # literal run of ctrl + 1 bytes
            length = ctrl + 1
            if i + length > n or o + length > size:
                raise PcdError("corrupt LZF data (literal run past the end)")
            out[o:o + length] = src[i:i + length]
            i += length
            o += length
        else:                              # back reference
            length = ctrl >> 5
            if length == 7:
                if i >= n:
                    raise PcdError("corrupt LZF data (truncated length)")
                length += src[i]
                i += 1
            if i >= n:
                raise PcdError("corrupt LZF data (truncated reference)")
            ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
            i += 1
            length += 2
            if ref < 0 or o + length > size:
                raise PcdError("corrupt LZF data (reference out of range)")
            if ref + length <= o:          # no overlap: one slice copy
                out[o:o + length] = out[ref:ref + length]
                o += length
            else:                          # overlapping run: byte by byte, as liblzf does
                for _ in range(length):
                    out[o] = out[ref]
                    o += 1
                    ref += 1
    if o != size:
        raise PcdError(f"corrupt LZF data ({o} bytes decompressed, header says {size})")
    return bytes(out)


def _parse_header(raw: bytes, where: str) -> Tuple[Dict[str, List[str]], int]:
    """-> (header entries by keyword, offset of the data)."""
    header: Dict[str, List[str]] = {}
    pos = 0
    while True:
        end = raw.find(b"\n", pos)
        if end < 0 or end > _MAX_HEADER_BYTES:
            raise PcdError(f"{where}: no DATA line in the header (not a PCD file?)")
        line = raw[pos:end].decode("ascii", errors="replace").strip()
        pos = end + 1
        if not line or line.startswith("#"):
            continue
        key, *vals = line.split()
        header[key.upper()] = vals
        if key.upper() == "DATA":
            return header, pos


def read_pcd(path: str | os.PathLike) -> PcdCloud:
    """Read a PCD file -> :class:`PcdCloud`. Raises PcdError (missing, malformed, truncated)."""
    where = str(path)
    try:
        raw = Path(path).read_bytes()
    except OSError as exc:
        raise PcdError(f"{where}: cannot read ({exc.strerror or exc})") from None
    header, offset = _parse_header(raw, where)
    try:
        names = header["FIELDS"]
        sizes = [int(v) for v in header["SIZE"]]
        types = [v.upper() for v in header["TYPE"]]
        counts = [int(v) for v in header.get("COUNT", ["1"] * len(names))]
        width = int(header["WIDTH"][0])
        height = int(header.get("HEIGHT", ["1"])[0])
        points = int(header.get("POINTS", [str(width * height)])[0])
        data = header["DATA"][0].lower()
    except KeyError as exc:
        raise PcdError(f"{where}: header has no {exc.args[0]} line") from None
    except (ValueError, IndexError):
        raise PcdError(f"{where}: header has a malformed SIZE / COUNT / WIDTH / HEIGHT / "
                       "POINTS line") from None
    if not (len(names) == len(sizes) == len(types) == len(counts)):
        raise PcdError(f"{where}: FIELDS, SIZE, TYPE and COUNT list different numbers of "
                       f"fields ({len(names)}, {len(sizes)}, {len(types)}, {len(counts)})")
    if points != width * height or points < 0:
        raise PcdError(f"{where}: POINTS {points} != WIDTH x HEIGHT {width} x {height}")
    for need in ("x", "y", "z"):
        if need not in names:
            raise PcdError(f"{where}: no '{need}' field (fields: {' '.join(names)})")
    dtypes = []
    for name, size, typ, count in zip(names, sizes, types, counts):
        dt = _TYPES.get((typ, size))
        if dt is None or count < 1:
            raise PcdError(f"{where}: field {name!r} has an unsupported TYPE {typ} / SIZE "
                           f"{size} / COUNT {count}")
        dtypes.append((dt, count))
    try:
        vp = tuple(float(v) for v in header.get("VIEWPOINT", "0 0 0 1 0 0 0".split()))
    except ValueError:
        raise PcdError(f"{where}: malformed VIEWPOINT line") from None
    body = raw[offset:]
    columns: Dict[str, np.ndarray] = {}

    if data == "ascii":
        text = body.decode("ascii", errors="replace").split()
        ncols = sum(c for _, c in dtypes)
        if len(text) < points * ncols:
            raise PcdError(f"{where}: truncated (ascii data holds {len(text) // max(ncols, 1)} "
                           f"of {points} points)")
        try:
            table = np.asarray(text[:points * ncols], dtype=np.float64).reshape(points, ncols)
        except ValueError:
            raise PcdError(f"{where}: non-numeric ascii data") from None
        col = 0
        for name, (dt, count) in zip(names, dtypes):
            a = table[:, col:col + count].astype(dt)
            columns.setdefault(name, a[:, 0] if count == 1 else a)
            col += count
    elif data == "binary":
        rec = np.dtype([(f"f{k}", dt, (count,)) for k, (dt, count) in enumerate(dtypes)])
        need = points * rec.itemsize
        if len(body) < need:
            raise PcdError(f"{where}: truncated (binary data holds {len(body)} of {need} bytes)")
        arr = np.frombuffer(body, dtype=rec, count=points)
        for k, name in enumerate(names):
            a = arr[f"f{k}"]
            columns.setdefault(name, a[:, 0].copy() if a.shape[1] == 1 else a.copy())
    elif data == "binary_compressed":
        if len(body) < 8:
            raise PcdError(f"{where}: truncated (no compressed-size header)")
        csize, usize = (int(v) for v in np.frombuffer(body[:8], dtype="<u4"))
        if len(body) < 8 + csize:
            raise PcdError(f"{where}: truncated (compressed data holds {len(body) - 8} of "
                           f"{csize} bytes)")
        try:
            plain = lzf_decompress(body[8:8 + csize], usize)
        except PcdError as exc:
            raise PcdError(f"{where}: {exc}") from None
        pos = 0                          # field-major: all of field 0, then field 1, ...
        for name, size, (dt, count) in zip(names, sizes, dtypes):
            nbytes = points * size * count
            if pos + nbytes > len(plain):
                raise PcdError(f"{where}: compressed data shorter than its fields")
            a = np.frombuffer(plain, dtype=dt, count=points * count, offset=pos)
            a = a.reshape(points, count) if count > 1 else a.copy()
            columns.setdefault(name, a)
            pos += nbytes
    else:
        raise PcdError(f"{where}: unsupported DATA {data!r} (ascii, binary, binary_compressed)")

    fields = {k: v for k, v in columns.items() if k != "_"}
    xyz = np.stack([np.asarray(fields[k], dtype=np.float32) for k in ("x", "y", "z")], axis=1)
    return PcdCloud(np.ascontiguousarray(xyz), fields, width, height, vp)


def intensity_0_1(cloud: PcdCloud) -> np.ndarray:
    """(N,) float32 intensity scaled to 0-1 as KITTI's .bin files hold it (zeros when the
    file has none): values above 1 are taken as 0-255 (or 0-65535) returns and divided."""
    for name in ("intensity", "reflectivity", "i"):
        if name in cloud.fields and np.ndim(cloud.fields[name]) == 1:
            v = np.asarray(cloud.fields[name], dtype=np.float32)
            top = float(np.nanmax(v)) if len(v) else 0.0
            if top > 255.0:
                v = v / 65535.0
            elif top > 1.0:
                v = v / 255.0
            return np.clip(np.nan_to_num(v, nan=0.0), 0.0, 1.0).astype(np.float32)
    return np.zeros(len(cloud), dtype=np.float32)
