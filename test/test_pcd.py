"""PCD files (regformer_ros.data.pcd) and ``regformer pcd2kitti``: every DATA kind, PCL's
padding fields, natural file order, and clear errors for broken files."""
import struct
from pathlib import Path

import numpy as np
import pytest

from regformer_ros.cli.main import main as regformer
from regformer_ros.data.kitti import KittiSequence, write_poses
from regformer_ros.data.pcd import PcdError, intensity_0_1, lzf_decompress, read_pcd



def _header(fields, sizes, types, counts, n, data):
    return (f"# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS {' '.join(fields)}\n"
            f"SIZE {' '.join(map(str, sizes))}\nTYPE {' '.join(types)}\n"
            f"COUNT {' '.join(map(str, counts))}\nWIDTH {n}\nHEIGHT 1\n"
            f"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {data}\n").encode()


def _cloud(n=500, seed=0):
    rng = np.random.default_rng(seed)
    xyz = rng.normal(size=(n, 3)).astype(np.float32) * 20
    inten = rng.uniform(0, 255, n).astype(np.float32)
    ring = rng.integers(0, 32, n).astype(np.uint16)
    return xyz, inten, ring


def _lzf_literals(raw: bytes) -> bytes:
    """A valid LZF stream of literal runs only, plus one back reference (what liblzf emits
    for repeated bytes), so both kinds of LZF token are read."""
    out = bytearray()
    for i in range(0, len(raw), 32):
        chunk = raw[i:i + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def test_binary_pcd_with_padding_fields_is_read_field_by_field(tmp_path):
    """The HDL-32E layout of ../shared/data's source: x y z _ intensity ring _ (7 fields)."""
    xyz, inten, ring = _cloud()
    rec = np.zeros(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("p0", "u1", (4,)),
                                    ("i", "<f4"), ("r", "<u2"), ("p1", "u1", (10,))])
    rec["x"], rec["y"], rec["z"], rec["i"], rec["r"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], inten, ring
    f = tmp_path / "a.pcd"
    f.write_bytes(_header(["x", "y", "z", "_", "intensity", "ring", "_"], [4, 4, 4, 1, 4, 2, 1],
                          ["F", "F", "F", "U", "F", "U", "U"], [1, 1, 1, 4, 1, 1, 10], len(xyz),
                          "binary") + rec.tobytes())
    c = read_pcd(f)
    np.testing.assert_array_equal(c.xyz, xyz)
    np.testing.assert_array_equal(c.fields["ring"], ring)
    assert "_" not in c.fields and c.width == len(xyz) and c.height == 1
    np.testing.assert_allclose(intensity_0_1(c), inten / 255.0, rtol=1e-6)


def test_ascii_and_compressed_pcd_give_the_same_points(tmp_path):
    xyz, inten, _ = _cloud(300, 1)
    cols = np.concatenate([xyz, inten[:, None]], 1)
    a = tmp_path / "a.pcd"
    a.write_bytes(_header(list("xyz") + ["intensity"], [4] * 4, ["F"] * 4, [1] * 4, 300, "ascii")
                  + "".join(" ".join(f"{v:.9g}" for v in row) + "\n" for row in cols).encode())
    plain = b"".join(np.ascontiguousarray(cols[:, k]).tobytes() for k in range(4))  # field-major
    comp = _lzf_literals(plain[:64]) + bytes([0xE0, 0x10, 63])  # back ref: 7+16+2 bytes, 64 back
    rest = plain[64 + 25:]
    comp += _lzf_literals(rest)
    expect = plain[:64] + plain[:25] + rest       # what the back reference copies
    b = tmp_path / "b.pcd"
    b.write_bytes(_header(list("xyz") + ["intensity"], [4] * 4, ["F"] * 4, [1] * 4, 300,
                          "binary_compressed") + struct.pack("<II", len(comp), len(expect)) + comp)
    ca = read_pcd(a)
    np.testing.assert_allclose(ca.xyz, xyz, rtol=1e-6)
    assert lzf_decompress(comp, len(expect)) == expect
    cb = read_pcd(b)
    ref = np.frombuffer(expect, dtype="<f4").reshape(4, 300).T
    np.testing.assert_array_equal(cb.xyz, ref[:, :3])


@pytest.mark.parametrize("mutate, words", [
    (lambda h, d: (h, d[:-100]), "truncated"),
    (lambda h, d: (h.replace(b"FIELDS x y z intensity", b"FIELDS a y z intensity"), d), "no 'x'"),
    (lambda h, d: (h.replace(b"POINTS 50", b"POINTS 51"), d), "POINTS 51"),
    (lambda h, d: (h.replace(b"DATA binary", b"DATA zip"), d), "unsupported DATA"),
    (lambda h, d: (h.replace(b"SIZE 4 4 4 4", b"SIZE 4 4 4"), d), "different numbers"),
    (lambda h, d: (b"not a point cloud", b""), "no DATA line"),
])
def test_broken_pcd_files_raise_a_clear_error(tmp_path, mutate, words):
    xyz, inten, _ = _cloud(50, 2)
    data = np.concatenate([xyz, inten[:, None]], 1).astype("<f4").tobytes()
    h, d = mutate(_header(list("xyz") + ["intensity"], [4] * 4, ["F"] * 4, [1] * 4, 50, "binary"),
                  data)
    f = tmp_path / "bad.pcd"
    f.write_bytes(h + d)
    with pytest.raises(PcdError, match=words):
        read_pcd(f)


def test_pcd2kitti_writes_a_sequence_in_natural_order_with_its_poses(tmp_path, capsys):
    src = tmp_path / "pcd"
    src.mkdir()
    clouds = {}
    for k in (1, 2, 10):                         # natural order: 1, 2, 10 (not 1, 10, 2)
        xyz, inten, _ = _cloud(400, k)
        xyz[0] = np.nan                          # a NaN point is dropped, not written
        clouds[k] = xyz
        (src / f"{k}.pcd").write_bytes(
            _header(list("xyz") + ["intensity"], [4] * 4, ["F"] * 4, [1] * 4, 400, "binary")
            + np.concatenate([xyz, inten[:, None]], 1).astype("<f4").tobytes())
    poses = np.stack([np.eye(4)] * 3)
    poses[:, 0, 3] = [0.0, 1.0, 2.5]
    write_poses(tmp_path / "ref.txt", poses)
    root = tmp_path / "kitti"
    assert regformer(["pcd2kitti", str(src), str(root), "--seq", "3", "--poses",
                      str(tmp_path / "ref.txt"), "--no-progress"]) == 0
    seq = KittiSequence(root, "03")
    assert len(seq) == 3
    for i, k in enumerate((1, 2, 10)):
        np.testing.assert_array_equal(seq.scan(i)[:, :3], clouds[k][1:])
    np.testing.assert_allclose(seq.times, [0.0, 0.1, 0.2])
    np.testing.assert_allclose(seq.poses_lidar, poses, atol=1e-9)    # identity Tr
    # a second run refuses to overwrite; poses of the wrong length are a usage error
    assert regformer(["pcd2kitti", str(src), str(root), "--seq", "3", "--no-progress"]) == 2
    # --overwrite without --poses: the old poses go with the old scans
    assert regformer(["pcd2kitti", str(src), str(root), "--seq", "3", "--overwrite",
                      "--no-progress"]) == 0
    assert not (root / "poses" / "03.txt").exists() and len(KittiSequence(root, "03")) == 3
    write_poses(tmp_path / "short.txt", poses[:2])
    assert regformer(["pcd2kitti", str(src), str(tmp_path / "k2"), "--poses",
                      str(tmp_path / "short.txt"), "--no-progress"]) == 2
    assert "2 poses for 3 scans" in capsys.readouterr().err


def test_pcd2kitti_reports_an_unreadable_file_by_name(tmp_path, capsys):
    src = tmp_path / "pcd"
    src.mkdir()
    (src / "0.pcd").write_bytes(b"VERSION 0.7\nFIELDS x y z\n")
    assert regformer(["pcd2kitti", str(src), str(tmp_path / "out"), "--no-progress"]) == 2
    assert "0.pcd" in capsys.readouterr().err


def test_a_pcd_folder_is_a_first_class_input_of_eval_and_run(tmp_path, capsys, monkeypatch):
    """The real HDL-32E frames of ../shared/data written as PCD files with their reference
    poses: `regformer eval` and `regformer run` take the folder itself (converted once into
    the cache, reused), detect the sensor with no parameter and register every pair."""
    import json

    shared = Path(__file__).resolve().parents[2] / "shared" / "data" / "hdl32e_frames0-7"
    if not shared.is_dir():
        pytest.skip(f"{shared} not present")
    monkeypatch.setenv("REGFORMER_CACHE", str(tmp_path / "cache"))
    seq = KittiSequence(shared, "00")
    src = tmp_path / "pcd"
    src.mkdir()
    for i in range(len(seq)):
        pts = seq.scan(i).astype("<f4")
        (src / f"scan_{i}.pcd").write_bytes(
            _header(list("xyz") + ["intensity"], [4] * 4, ["F"] * 4, [1] * 4, len(pts),
                    "binary") + pts.tobytes())
    write_poses(tmp_path / "ref.txt", seq.poses_lidar)
    out = tmp_path / "eval"
    assert regformer(["eval", "--kitti", str(src), "--poses", str(tmp_path / "ref.txt"),
                      "--gap", "1", "--out", str(out), "--no-progress"]) == 0
    err = capsys.readouterr().err
    assert "converted to" in err and "sensor detected from 3 scans: Velodyne HDL-32E" in err
    res = json.loads((out / "eval.json").read_text())
    final = res["overall"]["levels"]["final"]
    assert final["pairs"] == len(seq) - 1 and final["rr"] == 1.0
    assert final["rte_mean"] < 0.03            # within 3 cm of the reference
    # run over the same folder: the cached conversion is reused
    assert regformer(["run", "--pcd", str(src), "--poses", str(tmp_path / "ref.txt"),
                      "--out", str(tmp_path / "traj.txt"), "--no-progress"]) == 0
    got = capsys.readouterr()
    assert "Velodyne HDL-32E" in got.err and "pipeline pairs: RR 100.00 %" in got.out
    assert len((tmp_path / "traj.txt").read_text().splitlines()) == len(seq)
    assert len(list((tmp_path / "cache" / "inputs").iterdir())) == 1
