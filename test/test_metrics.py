"""Metrics: RTE / RRE / RR against hand-computed values, trajectory files, KITTI drift, ATE."""
from __future__ import annotations

import math

import numpy as np
import pytest

from regformer_ros import metrics, protocol
from regformer_ros.geometry import euler_to_matrix, make_transform


def _rot(axis: str, deg: float) -> np.ndarray:
    a = math.radians(deg)
    c, s = math.cos(a), math.sin(a)
    if axis == "z":
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    if axis == "x":
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def _random_poses(n: int, rng: np.random.Generator) -> np.ndarray:
    return np.stack([make_transform(euler_to_matrix(*rng.uniform(-3, 3, 3)), rng.normal(size=3) * 10)
                     for _ in range(n)])


# ---------------------------------------------------------------- RTE / RRE


def test_rte_known_offset():
    gt = make_transform(_rot("z", 30), [1.0, 2.0, 3.0])
    est = gt.copy()
    est[:3, 3] += [3.0, 0.0, 4.0]
    assert metrics.rte(est, gt) == pytest.approx(5.0, abs=1e-12)
    assert metrics.rre_deg(est, gt) == pytest.approx(0.0, abs=1e-5)


@pytest.mark.parametrize("axis", ["x", "y", "z"])
@pytest.mark.parametrize("deg", [0.5, 5.0, 37.0, 120.0, 179.0])
def test_rre_known_angle(axis, deg):
    rng = np.random.default_rng(0)
    gt = _random_poses(1, rng)[0]
    est = gt.copy()
    est[:3, :3] = gt[:3, :3] @ _rot(axis, deg)  # a rotation of exactly `deg` apart
    assert metrics.rre_deg(est, gt) == pytest.approx(deg, abs=1e-6)
    assert metrics.rre_deg(gt, est) == pytest.approx(deg, abs=1e-6)  # symmetric


def test_rre_clips_round_off():
    # trace slightly above 3 from round-off must give 0, not NaN
    R = np.eye(4)
    R[:3, :3] *= 1.0 + 1e-12
    assert metrics.rre_deg(R, np.eye(4)) == 0.0
    # exactly opposite rotation (180 deg) with trace slightly below -1
    F = make_transform(np.diag([1.0, -1.0, -1.0]) * (1 + 1e-12))
    assert metrics.rre_deg(F, np.eye(4)) == pytest.approx(180.0)


def test_vectorised_matches_loop():
    rng = np.random.default_rng(1)
    a, b = _random_poses(7, rng), _random_poses(7, rng)
    t = metrics.rte(a, b)
    r = metrics.rre_deg(a, b)
    assert t.shape == (7,) and r.shape == (7,)
    for i in range(7):
        assert t[i] == pytest.approx(metrics.rte(a[i], b[i]))
        assert r[i] == pytest.approx(metrics.rre_deg(a[i], b[i]))
    with pytest.raises(ValueError, match="4, 4"):
        metrics.rte(np.eye(3), np.eye(3))


# ---------------------------------------------------------------- summary


def test_registration_summary_mix():
    gt = np.tile(np.eye(4), (5, 1, 1))
    est = gt.copy()
    est[0, :3, 3] = [0.1, 0.0, 0.0]                       # success: RTE 0.1, RRE 0
    est[1, :3, :3] = _rot("z", 1.0)                      # success: RTE 0, RRE 1
    est[1, :3, 3] = [0.0, 0.3, 0.0]                      # ... RTE 0.3
    est[2, :3, 3] = [protocol.RTE_THRESHOLD_M + 0.5, 0, 0]   # failure: RTE too big
    est[3, :3, :3] = _rot("x", protocol.RRE_THRESHOLD_DEG + 1.0)  # failure: RRE too big
    est[4] = np.nan                                       # failure: no estimate
    s = metrics.registration_summary(est, gt)
    assert s["pairs"] == 5 and s["successes"] == 2
    assert s["rr"] == pytest.approx(0.4)
    assert s["rte_mean"] == pytest.approx(0.2)
    assert s["rte_std"] == pytest.approx(0.1)
    assert s["rre_mean"] == pytest.approx(0.5, abs=1e-6)
    assert s["rre_std"] == pytest.approx(0.5, abs=1e-6)
    assert s["success"].tolist() == [True, True, False, False, False]
    assert s["rte"].shape == (5,) and s["rre"].shape == (5,)
    assert s["rte"][2] == pytest.approx(protocol.RTE_THRESHOLD_M + 0.5)
    assert s["rre"][3] == pytest.approx(protocol.RRE_THRESHOLD_DEG + 1.0)
    assert np.isinf(s["rte"][4])
    line = metrics.format_summary(s, "08")
    assert "RR 40.00 % (2/5)" in line


def test_threshold_is_strict():
    gt = np.tile(np.eye(4), (1, 1, 1))
    est = gt.copy()
    est[0, 0, 3] = protocol.RTE_THRESHOLD_M  # RTE == threshold -> failure (strict <)
    assert metrics.registration_summary(est, gt)["successes"] == 0


def test_registration_summary_zero_successes_is_nan_safe(recwarn):
    gt = np.tile(np.eye(4), (3, 1, 1))
    est = gt.copy()
    est[:, 0, 3] = 10.0
    s = metrics.registration_summary(est, gt)
    assert s["successes"] == 0 and s["rr"] == 0.0
    assert all(math.isnan(s[k]) for k in ("rte_mean", "rte_std", "rre_mean", "rre_std"))
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]
    with pytest.raises(ValueError):
        metrics.registration_summary(est[:2], gt)


def test_recall_curve_and_plot(tmp_path):
    e_t = np.array([0.1, 0.5, 1.5, 3.0])
    e_r = np.array([0.2, 1.0, 6.0, 0.1])
    ok_r = e_r < protocol.RRE_THRESHOLD_DEG
    curve = metrics.recall_curve(e_t, ok_r, np.array([0.0, 0.2, 1.0, 2.0, 10.0]))
    # pair 2 fails RRE, pair 3 passes RRE but RTE 3.0
    np.testing.assert_allclose(curve, [0.0, 0.25, 0.5, 0.5, 0.75])
    p = metrics.recall_curve_plot({"a": (e_t, e_r), "b": (e_t * 0.5, e_r * 0.5)},
                                  tmp_path / "sub" / "rr.png")
    assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError):
        metrics.recall_curve_plot({}, tmp_path / "x.png")


# ---------------------------------------------------------------- trajectory files


def test_kitti_traj_is_evo_parsable(tmp_path):
    """Emulate evo's KITTI parser strictly: every line exactly 12 floats, np.loadtxt, 3 x 4."""
    rng = np.random.default_rng(2)
    poses = _random_poses(6, rng)
    poses[0] = np.eye(4)
    path = metrics.write_kitti_traj(tmp_path / "est.txt", poses)
    lines = path.read_text().splitlines()
    assert len(lines) == 6
    for line in lines:
        toks = line.split(" ")  # evo splits on single spaces (csv reader, delimiter ' ')
        assert len(toks) == 12
        [float(t) for t in toks]
    mat = np.loadtxt(path)
    assert mat.shape == (6, 12)
    back = mat.reshape(-1, 3, 4)
    np.testing.assert_allclose(back, poses[:, :3, :4], rtol=1e-8, atol=1e-12)
    np.testing.assert_allclose(metrics.read_kitti_traj(path), poses, rtol=1e-8, atol=1e-12)
    with pytest.raises(ValueError, match="not finite"):
        bad = poses.copy()
        bad[3, 0, 0] = np.nan
        metrics.write_kitti_traj(tmp_path / "bad.txt", bad)


def test_tum_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    poses = _random_poses(20, rng)
    # include a rotation by ~180 degrees (w ~ 0), where quaternion sign handling matters
    poses[5, :3, :3] = _rot("y", 179.999)
    stamps = 1_700_000_000.0 + np.arange(20) * 0.1
    path = metrics.write_tum_traj(tmp_path / "t.tum", stamps, poses)
    first = [ln for ln in path.read_text().splitlines() if not ln.startswith("#")][0]
    vals = [float(v) for v in first.split()]
    assert len(vals) == 8
    # TUM order: tx ty tz qx qy qz qw
    from regformer_ros.geometry import matrix_to_quat_np
    q = matrix_to_quat_np(poses[0, :3, :3])
    np.testing.assert_allclose(vals[4:], [q[1], q[2], q[3], q[0]], atol=1e-12)
    s2, p2 = metrics.read_tum_traj(path)
    np.testing.assert_allclose(s2, stamps, rtol=0, atol=1e-6)
    np.testing.assert_allclose(p2, poses, atol=1e-9)
    with pytest.raises(ValueError, match="stamps"):
        metrics.write_tum_traj(tmp_path / "x.tum", stamps[:3], poses)
    (tmp_path / "bad.tum").write_text("0 1 2 3\n")
    with pytest.raises(ValueError, match="8 numbers"):
        metrics.read_tum_traj(tmp_path / "bad.tum")


# ---------------------------------------------------------------- drift / ATE


def _straight_line(n: int, step_m: float, yaw_rate_deg: float = 0.0) -> np.ndarray:
    poses = np.tile(np.eye(4), (n, 1, 1))
    for i in range(1, n):
        d = make_transform(_rot("y", yaw_rate_deg), [0.0, 0.0, step_m])  # camera frame: forward z
        poses[i] = poses[i - 1] @ d
    return poses


def test_kitti_drift_constant_scale_error():
    gt = _straight_line(900, 1.0)                      # 899 m straight ahead
    est = gt.copy()
    est[:, :3, 3] *= 1.01                              # 1 % scale error
    d = metrics.kitti_drift(gt, est)
    assert d["valid"] and d["segments"] > 0
    # with 1 m steps the devkit's strict '>' makes each segment L + 1 m long: 1 % * (L + 1) / L
    expected = np.mean([1.0 * (L + 1) / L for L, v in d["per_length"].items()
                        for _ in range(v["segments"])])
    assert d["t_err_pct"] == pytest.approx(expected, rel=1e-3)
    assert 1.0 < d["t_err_pct"] < 1.011
    assert d["r_err_deg_per_100m"] == pytest.approx(0.0, abs=1e-6)
    assert set(d["per_length"]) == set(float(L) for L in protocol.KITTI_DRIFT_SEGMENTS_M)
    # segment count by hand: first frames 0, 10, ...; L fits when first + L + 1 <= 899
    n_expected = sum(1 for f in range(0, 900, 10) for L in protocol.KITTI_DRIFT_SEGMENTS_M
                     if f + L + 1 <= 899)
    assert d["segments"] == n_expected
    assert not any(math.isnan(v) for v in (d["t_err_pct"], d["r_err_deg_per_100m"]))
    # on a curving path the scale error still shows as ~1 % (chord slightly shorter than arc)
    curved = _straight_line(900, 1.0, yaw_rate_deg=0.05)
    est_c = curved.copy()
    est_c[:, :3, 3] *= 1.01
    dc = metrics.kitti_drift(curved, est_c)
    assert 0.97 < dc["t_err_pct"] < 1.011


def test_kitti_drift_rotation_error():
    gt = _straight_line(300, 1.0)
    est = _straight_line(300, 1.0, yaw_rate_deg=0.01)  # heading drifts 0.01 deg per metre
    d = metrics.kitti_drift(gt, est, lengths=(100,))
    # a 101 m segment accumulates 101 steps * 0.01 deg -> per 100 m: 1.01 deg
    assert d["r_err_deg_per_100m"] == pytest.approx(1.01, rel=1e-6)


def test_kitti_drift_short_trajectory_flags():
    gt = _straight_line(50, 1.0)  # 49 m < 100 m
    d = metrics.kitti_drift(gt, gt)
    assert d["segments"] == 0 and d["valid"] is False
    assert math.isnan(d["t_err_pct"]) and "too short" in d["reason"]
    assert d["ate_rmse_m"] == pytest.approx(0.0)
    with pytest.raises(ValueError, match="differ"):
        metrics.kitti_drift(gt, gt[:10])


def test_ate_rmse_and_alignment():
    rng = np.random.default_rng(4)
    gt = _straight_line(50, 1.0, yaw_rate_deg=2.0)
    est = gt.copy()
    est[:, :3, 3] += [0.3, 0.0, 0.4]  # constant offset of 0.5 m
    assert metrics.ate_rmse(gt, est) == pytest.approx(0.5)
    assert metrics.ate_rmse(gt, est, align=True) == pytest.approx(0.0, abs=1e-9)
    # a rigidly moved trajectory aligns back exactly
    T = make_transform(euler_to_matrix(0.1, -0.2, 1.0), [5.0, -3.0, 2.0])
    moved = T @ gt
    assert metrics.ate_rmse(gt, moved) > 1.0
    assert metrics.ate_rmse(gt, moved, align=True) == pytest.approx(0.0, abs=1e-9)
    noisy = gt.copy()
    noisy[:, :3, 3] += rng.normal(scale=0.1, size=(50, 3))
    assert 0.05 < metrics.ate_rmse(gt, noisy) < 0.3


def test_umeyama_scale():
    rng = np.random.default_rng(5)
    src = rng.normal(size=(30, 3))
    R = euler_to_matrix(0.3, 0.2, -1.0)
    dst = 2.5 * src @ R.T + [1.0, 2.0, 3.0]
    T, s = metrics.umeyama_alignment(src, dst, with_scale=True)
    assert s == pytest.approx(2.5)
    np.testing.assert_allclose(T[:3, :3], R, atol=1e-9)
    np.testing.assert_allclose(T[:3, 3], [1.0, 2.0, 3.0], atol=1e-9)


def test_trajectory_plot(tmp_path):
    gt = _straight_line(30, 1.0, yaw_rate_deg=3.0)
    p = metrics.trajectory_plot(tmp_path / "traj.png", gt, {"a": gt, "b": gt * 1.0}, title="t")
    assert p.read_bytes()[:4] == b"\x89PNG"
    p2 = metrics.trajectory_plot(tmp_path / "xy.png", None, gt, axes=(0, 1))
    assert p2.is_file()
    with pytest.raises(ValueError, match="axes"):
        metrics.trajectory_plot(tmp_path / "z.png", gt, gt, axes=(1, 1))


def _devkit_reference(poses_gt, poses_result, lengths):
    """A literal port of evaluate_odometry.cpp's calcSequenceErrors (float64), for comparison."""
    dist = [0.0]
    for i in range(1, len(poses_gt)):
        dist.append(dist[i - 1] + float(np.linalg.norm(poses_gt[i - 1][:3, 3] - poses_gt[i][:3, 3])))
    errs = []
    for first in range(0, len(poses_gt), 10):
        for L in lengths:
            last = next((i for i in range(first, len(dist)) if dist[i] > dist[first] + L), -1)
            if last == -1:
                continue
            d_gt = np.linalg.inv(poses_gt[first]) @ poses_gt[last]
            d_res = np.linalg.inv(poses_result[first]) @ poses_result[last]
            E = np.linalg.inv(d_res) @ d_gt
            d = 0.5 * (E[0, 0] + E[1, 1] + E[2, 2] - 1.0)
            r = math.acos(max(min(d, 1.0), -1.0))
            t = float(np.linalg.norm(E[:3, 3]))
            errs.append((r / L, t / L))
    r_err = sum(e[0] for e in errs) / len(errs)
    t_err = sum(e[1] for e in errs) / len(errs)
    return 100.0 * t_err, math.degrees(r_err) * 100.0, len(errs)


def test_kitti_drift_matches_devkit_port():
    rng = np.random.default_rng(6)
    gt = np.tile(np.eye(4), (350, 1, 1))
    est = gt.copy()
    for i in range(1, 350):
        step = make_transform(euler_to_matrix(*rng.normal(scale=[0.002, 0.01, 0.002])),
                              [rng.normal(scale=0.05), rng.normal(scale=0.02), 1.0 + 0.3 * rng.random()])
        noise = make_transform(euler_to_matrix(*rng.normal(scale=0.001, size=3)),
                               rng.normal(scale=0.01, size=3))
        gt[i] = gt[i - 1] @ step
        est[i] = est[i - 1] @ step @ noise
    t_ref, r_ref, n_ref = _devkit_reference(gt, est, protocol.KITTI_DRIFT_SEGMENTS_M)
    d = metrics.kitti_drift(gt, est)
    assert d["segments"] == n_ref > 0
    assert d["t_err_pct"] == pytest.approx(t_ref, rel=1e-9)
    assert d["r_err_deg_per_100m"] == pytest.approx(r_ref, rel=1e-6)


def test_track_errors_split_an_overshoot_from_a_sideways_error():
    """Issue 35's report: the translation error along the true motion (signed: overshoot > 0)
    and across it; standing pairs have no along-track direction."""
    from regformer_ros.metrics import registration_summary, track_errors
    gt = np.stack([np.eye(4)] * 3)
    gt[0, :3, 3] = [4.8, 0.0, 0.0]          # along x
    gt[1, :3, 3] = [0.0, 3.0, 0.0]          # along y
    est = gt.copy()
    est[0, :3, 3] += [0.6, 0.1, 0.0]         # 0.6 m overshoot, 0.1 m across
    est[1, :3, 3] += [0.2, -0.3, 0.0]        # 0.3 m short, 0.2 m across
    along, across = track_errors(est, gt)
    np.testing.assert_allclose(along[:2], [0.6, -0.3], atol=1e-12)
    np.testing.assert_allclose(across[:2], [0.1, 0.2], atol=1e-12)
    assert np.isnan(along[2]) and np.isnan(across[2])       # did not move
    s = registration_summary(est, gt, rte_threshold=2.0)
    assert s["along_mean"] == pytest.approx(0.15) and s["across_mean"] == pytest.approx(0.15)
    assert s["along_abs_mean"] == pytest.approx(0.45)
