"""Evaluation metrics: pair registration (RTE / RRE / RR), trajectory files and drift.

Pair registration follows the DGR / HRegNet protocol of the spec (section 8)::

    RTE = ||t_est - t_gt||_2                                   metres
    RRE = arccos((trace(R_est^T R_gt) - 1) / 2)                degrees, argument clipped to [-1, 1]
    success  <=>  RTE < protocol.RTE_THRESHOLD_M  and  RRE < protocol.RRE_THRESHOLD_DEG
    RR = successes / pairs; mean / std of RTE and RRE over the successful pairs only.

Trajectories are (N, 4, 4) float64 pose arrays (pose i maps frame i's points into the world /
odom frame). They are written as KITTI files (3 x 4 row-major per line, what ``evo_ape kitti``
reads) or TUM files (``timestamp tx ty tz qx qy qz qw``). ``kitti_drift`` reproduces the KITTI
odometry devkit's ``evaluate_odometry.cpp`` (translational error in %, rotational error in
deg / 100 m over segments of ``protocol.KITTI_DRIFT_SEGMENTS_M``).

Plots use matplotlib's Agg backend (no display needed) and are imported lazily.
"""
from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np

from . import protocol
from .data.kitti import read_poses, write_poses
from .fileio import atomic_write
from .geometry import invert_transform, matrix_to_quat_np, quat_to_matrix_np, yaw_transform

ArrayPair = Tuple[np.ndarray, np.ndarray]

# ---------------------------------------------------------------------------------------------
# pair registration
# ---------------------------------------------------------------------------------------------


def _as_transforms(T: np.ndarray, name: str) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.ndim < 2 or T.shape[-2:] != (4, 4):
        raise ValueError(f"{name}: expected (..., 4, 4) transforms, got shape {T.shape}")
    return T


def _scalar_or_array(x: np.ndarray):
    return float(x) if x.ndim == 0 else x


def rte(T_est: np.ndarray, T_gt: np.ndarray):
    """Relative translation error ||t_est - t_gt||_2 (metres).

    Args:
        T_est, T_gt: (4, 4) or (N, 4, 4) transforms (broadcast against each other).
    Returns:
        float for single transforms, else (N,) float64.
    """
    T_est, T_gt = _as_transforms(T_est, "T_est"), _as_transforms(T_gt, "T_gt")
    return _scalar_or_array(np.linalg.norm(T_est[..., :3, 3] - T_gt[..., :3, 3], axis=-1))


def rre_deg(T_est: np.ndarray, T_gt: np.ndarray):
    """Relative rotation error arccos((trace(R_est^T R_gt) - 1) / 2) in degrees.

    The arccos argument is clipped to [-1, 1] (round-off on near-identical rotations).

    Args:
        T_est, T_gt: (4, 4) or (N, 4, 4) transforms (only the 3 x 3 blocks are read).
    Returns:
        float for single transforms, else (N,) float64 in [0, 180].
    """
    T_est, T_gt = _as_transforms(T_est, "T_est"), _as_transforms(T_gt, "T_gt")
    # trace(A^T B) = sum_ij A_ij B_ij
    tr = np.sum(T_est[..., :3, :3] * T_gt[..., :3, :3], axis=(-2, -1))
    with np.errstate(invalid="ignore"):
        c = np.clip((tr - 1.0) / 2.0, -1.0, 1.0)
    return _scalar_or_array(np.degrees(np.arccos(c)))


def success_mask(rte_m: np.ndarray, rre: np.ndarray,
                 rte_threshold: float = protocol.RTE_THRESHOLD_M,
                 rre_threshold: float = protocol.RRE_THRESHOLD_DEG) -> np.ndarray:
    """(N,), (N,) -> (N,) bool: RTE < rte_threshold and RRE < rre_threshold (NaN -> failure)."""
    rte_m = np.asarray(rte_m, dtype=np.float64)
    rre = np.asarray(rre, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        return (rte_m < rte_threshold) & (rre < rre_threshold)


def is_wrong_pose(T_est: np.ndarray, T_gt: np.ndarray) -> bool:
    """(4, 4), (4, 4) -> whether T_est is a wrong pose by the verification protocol: farther
    than ``protocol.WRONG_POSE_M`` or ``WRONG_POSE_DEG`` from T_gt (an accepted wrong pose is
    a false accept)."""
    return bool(rte(T_est, T_gt) > protocol.WRONG_POSE_M
                or rre_deg(T_est, T_gt) > protocol.WRONG_POSE_DEG)


def adversarial_starts(T_gt: np.ndarray):
    """Wrong starts for a verifier built from a true T_ts (4, 4): shifted along the travel by
    +-1, 3, 5 m, yawed by +-5, 15, 30 deg, mirrored (yaw 180 deg) and reversed (the inverse)
    -> list of (name, (4, 4) start). ``benchmarks/verification_rates.py`` and the refiner's
    tests refine each and count an accepted wrong result (``is_wrong_pose``) as a false
    accept."""
    t = T_gt[:3, 3]
    d = t / np.linalg.norm(t) if np.linalg.norm(t) > 0.05 else np.array([1.0, 0.0, 0.0])
    out = []
    for m in (-5, -3, -1, 1, 3, 5):
        S = np.eye(4)
        S[:3, 3] = m * d
        out.append((f"shift{m:+d}m", S @ T_gt))
    for a in (-30, -15, -5, 5, 15, 30):
        out.append((f"yaw{a:+d}", T_gt @ yaw_transform(a)))
    out.append(("mirrored", T_gt @ yaw_transform(180.0)))
    out.append(("reversed", invert_transform(T_gt)))
    return out


def _mean_std(x: np.ndarray) -> Tuple[float, float]:
    if x.size == 0:
        return math.nan, math.nan
    return float(np.mean(x)), float(np.std(x))


def registration_summary(T_est: np.ndarray, T_gt: np.ndarray,
                         rte_threshold: float = protocol.RTE_THRESHOLD_M,
                         rre_threshold: float = protocol.RRE_THRESHOLD_DEG) -> Dict[str, object]:
    """Summarise pair registration with the paper's protocol.

    Args:
        T_est: (N, 4, 4) estimated transforms (a non-finite estimate counts as a failure).
        T_gt: (N, 4, 4) ground-truth transforms.
        rte_threshold, rre_threshold: success thresholds (default: the protocol's).
    Returns:
        dict with
          ``pairs`` (int), ``successes`` (int), ``rr`` (successes / pairs, NaN for no pairs),
          ``rte_mean``, ``rte_std`` (m), ``rre_mean``, ``rre_std`` (deg) over the SUCCESSFUL pairs
          (NaN when there are none; std is the population std, ddof = 0),
          ``rte`` (N,), ``rre`` (N,), ``success`` (N,) bool arrays over all pairs,
          ``rte_threshold``, ``rre_threshold`` used.
    """
    T_est, T_gt = _as_transforms(T_est, "T_est"), _as_transforms(T_gt, "T_gt")
    if T_est.ndim == 2:
        T_est = T_est[None]
    if T_gt.ndim == 2:
        T_gt = T_gt[None]
    if T_est.ndim != 3 or T_est.shape != T_gt.shape:
        raise ValueError(f"T_est {T_est.shape} and T_gt {T_gt.shape} must both be (N, 4, 4)")
    if not np.all(np.isfinite(T_gt)):
        raise ValueError("T_gt contains non-finite values")
    e_t = np.atleast_1d(rte(T_est, T_gt))
    e_r = np.atleast_1d(rre_deg(T_est, T_gt))
    # A NaN estimate gives NaN errors: count it as failure with infinite error.
    e_t = np.where(np.isfinite(e_t), e_t, np.inf)
    e_r = np.where(np.isfinite(e_r), e_r, np.inf)
    ok = success_mask(e_t, e_r, rte_threshold, rre_threshold)
    n = int(len(ok))
    k = int(ok.sum())
    rte_mean, rte_std = _mean_std(e_t[ok])
    rre_mean, rre_std = _mean_std(e_r[ok])
    along, across = track_errors(T_est, T_gt)
    use = ok & np.isfinite(along)
    return {
        "pairs": n,
        "successes": k,
        "rr": k / n if n else math.nan,
        "rte_mean": rte_mean,
        "rte_std": rte_std,
        "rre_mean": rre_mean,
        "rre_std": rre_std,
        "rte": e_t,
        "rre": e_r,
        "success": ok,
        "rte_threshold": float(rte_threshold),
        "rre_threshold": float(rre_threshold),
        # the translation error split along / across the true motion, over the successful
        # pairs that moved: a mean along-track error is a bias (over- or undershoot)
        "along_mean": float(np.mean(along[use])) if use.any() else math.nan,
        "along_abs_mean": float(np.mean(np.abs(along[use]))) if use.any() else math.nan,
        "across_mean": float(np.mean(across[use])) if use.any() else math.nan,
        "along": along, "across": across,
    }


#: pairs that moved less than this (m) have no along-track direction
MIN_TRACK_MOTION_M = 0.05


def track_errors(T_est: np.ndarray, T_gt: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    """(N, 4, 4) estimated and true T_ts -> (along (N,), across (N,)) metres: the translation
    error projected on the true motion's direction (positive: overshoot) and its norm
    across it. NaN where the true motion is under ``MIN_TRACK_MOTION_M`` or the estimate is
    not finite."""
    T_est, T_gt = np.asarray(T_est, dtype=np.float64), np.asarray(T_gt, dtype=np.float64)
    if T_est.ndim == 2:
        T_est, T_gt = T_est[None], T_gt[None]
    t_gt = T_gt[:, :3, 3]
    e = T_est[:, :3, 3] - t_gt
    n = np.linalg.norm(t_gt, axis=1)
    moved = n >= MIN_TRACK_MOTION_M
    u = np.where(moved[:, None], t_gt / np.where(moved, n, 1.0)[:, None], np.nan)
    along = np.einsum("ij,ij->i", e, u)
    across = np.linalg.norm(e - along[:, None] * u, axis=1)
    bad = ~np.isfinite(along) | ~np.isfinite(across)
    return np.where(bad, np.nan, along), np.where(bad, np.nan, across)


def nees(errors: np.ndarray, covs: np.ndarray, ref_var=None) -> np.ndarray:
    """Normalised estimation error squared per axis: (N, 6) errors (``pose_difference`` of
    estimate and truth, ROS order), (N, 6, 6) covariances -> (6,) mean e_k^2 / C_kk (1 =
    consistent, above 1 optimistic). ``ref_var`` (6,): the reference's own variance, added to
    each C_kk."""
    errors = np.asarray(errors, dtype=np.float64).reshape(-1, 6)
    covs = np.asarray(covs, dtype=np.float64).reshape(-1, 6, 6)
    var = np.einsum("nkk->nk", covs) + (0.0 if ref_var is None else np.asarray(ref_var))
    return np.mean(errors ** 2 / var, axis=0)


def format_summary(summary: Mapping[str, object], name: str = "") -> str:
    """One line: ``name: RR 99.80 % (998/1000)  RTE 0.080 +- 0.110 m  RRE 0.230 +- 0.210 deg``."""
    s = summary
    head = f"{name}: " if name else ""
    rr = s["rr"]
    rr_txt = "n/a" if not np.isfinite(rr) else f"{100.0 * rr:.2f} %"
    return (f"{head}RR {rr_txt} ({s['successes']}/{s['pairs']})  "
            f"RTE {s['rte_mean']:.3f} +- {s['rte_std']:.3f} m  "
            f"RRE {s['rre_mean']:.3f} +- {s['rre_std']:.3f} deg")


def recall_curve(errors: np.ndarray, other_ok: np.ndarray, thresholds: np.ndarray) -> np.ndarray:
    """Fraction of pairs with ``errors < threshold`` and ``other_ok``, for each threshold.

    Args:
        errors: (N,) one error (RTE or RRE) per pair.
        other_ok: (N,) bool, the other criterion at its protocol threshold.
        thresholds: (M,) thresholds.
    Returns:
        (M,) recall in [0, 1] (NaN-free; 0 for N = 0).
    """
    errors = np.asarray(errors, dtype=np.float64)
    other_ok = np.asarray(other_ok, dtype=bool)
    thresholds = np.asarray(thresholds, dtype=np.float64)
    if errors.size == 0:
        return np.zeros(thresholds.shape)
    with np.errstate(invalid="ignore"):
        hit = (errors[None, :] < thresholds[:, None]) & other_ok[None, :]
    return hit.mean(axis=1)


def save_figure(fig, path: str | os.PathLike, dpi: int = 100) -> Path:
    """Write a matplotlib figure atomically (format from the suffix, PNG without one; parent
    folders created) and close it."""
    import matplotlib.pyplot as plt

    path = Path(path)
    try:
        with atomic_write(path) as tmp:
            fig.savefig(tmp, dpi=dpi, format=path.suffix.lstrip(".") or "png")
    finally:
        plt.close(fig)
    return path


def recall_curve_plot(results: Mapping[str, ArrayPair], path: str | os.PathLike,
                      title: str = "Registration recall",
                      rte_threshold: float = protocol.RTE_THRESHOLD_M,
                      rre_threshold: float = protocol.RRE_THRESHOLD_DEG) -> Path:
    """Plot registration recall against the RTE and the RRE threshold (two panels) as a PNG.

    Left: recall vs the RTE threshold, RRE held at ``rre_threshold``. Right: recall vs the RRE
    threshold, RTE held at ``rte_threshold``. The protocol thresholds are marked (dashed).

    Args:
        results: name -> (rte (N,), rre (N,)) per method / sequence.
        path: output .png path (parent folders are created).
    Returns:
        the written path.
    """
    if not results:
        raise ValueError("recall_curve_plot: no results to plot")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t_axis = np.linspace(0.0, 2.0 * rte_threshold, 201)
    r_axis = np.linspace(0.0, 2.0 * rre_threshold, 201)
    fig, (ax_t, ax_r) = plt.subplots(1, 2, figsize=(10, 4), constrained_layout=True)
    for name, (e_t, e_r) in results.items():
        e_t = np.asarray(e_t, dtype=np.float64).reshape(-1)
        e_r = np.asarray(e_r, dtype=np.float64).reshape(-1)
        if e_t.shape != e_r.shape:
            raise ValueError(f"{name}: rte {e_t.shape} and rre {e_r.shape} differ in length")
        with np.errstate(invalid="ignore"):
            ok_r = e_r < rre_threshold
            ok_t = e_t < rte_threshold
        rr = float(np.mean(ok_t & ok_r)) if e_t.size else math.nan
        label = f"{name} (RR {100 * rr:.1f} %, n={e_t.size})"
        ax_t.plot(t_axis, 100.0 * recall_curve(e_t, ok_r, t_axis), label=label)
        ax_r.plot(r_axis, 100.0 * recall_curve(e_r, ok_t, r_axis), label=label)
    ax_t.axvline(rte_threshold, color="k", ls="--", lw=1, label=f"RTE < {rte_threshold:g} m")
    ax_r.axvline(rre_threshold, color="k", ls="--", lw=1, label=f"RRE < {rre_threshold:g} deg")
    ax_t.set(xlabel="RTE threshold (m)", ylabel="registration recall (%)",
             title=f"RRE < {rre_threshold:g} deg", ylim=(0, 101), xlim=(0, t_axis[-1]))
    ax_r.set(xlabel="RRE threshold (deg)", ylabel="registration recall (%)",
             title=f"RTE < {rte_threshold:g} m", ylim=(0, 101), xlim=(0, r_axis[-1]))
    for ax in (ax_t, ax_r):
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower right", fontsize=8)
    fig.suptitle(title)
    return save_figure(fig, path)


# ---------------------------------------------------------------------------------------------
# trajectory files
# ---------------------------------------------------------------------------------------------


def _as_trajectory(poses: np.ndarray, name: str = "poses") -> np.ndarray:
    poses = np.asarray(poses, dtype=np.float64)
    if poses.ndim != 3 or poses.shape[1:] != (4, 4):
        raise ValueError(f"{name}: expected (N, 4, 4) poses, got shape {poses.shape}")
    if not np.all(np.isfinite(poses)):
        bad = int(np.argmax(~np.all(np.isfinite(poses), axis=(1, 2))))
        raise ValueError(f"{name}: pose {bad} is not finite")
    return poses


def write_kitti_traj(path: str | os.PathLike, poses: np.ndarray) -> Path:
    """Write (N, 4, 4) poses as a KITTI trajectory (12 numbers per line, ``evo_ape kitti``)."""
    poses = _as_trajectory(poses)
    write_poses(path, poses)
    return Path(path)


def read_kitti_traj(path: str | os.PathLike) -> np.ndarray:
    """Read a KITTI trajectory -> (N, 4, 4) float64."""
    return read_poses(path)


def write_tum_traj(path: str | os.PathLike, stamps: np.ndarray, poses: np.ndarray) -> Path:
    """Write a TUM trajectory: one ``timestamp tx ty tz qx qy qz qw`` line per pose.

    Args:
        stamps: (N,) timestamps in seconds (float) -- convert nanoseconds with ``ns * 1e-9``.
        poses: (N, 4, 4) poses.
    """
    poses = _as_trajectory(poses)
    stamps = np.asarray(stamps, dtype=np.float64).reshape(-1)
    if stamps.shape[0] != poses.shape[0]:
        raise ValueError(f"{stamps.shape[0]} stamps for {poses.shape[0]} poses")
    if not np.all(np.isfinite(stamps)):
        raise ValueError("stamps contain non-finite values")
    q_wxyz = matrix_to_quat_np(poses[:, :3, :3]).reshape(-1, 4)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w") as f:
        f.write("# timestamp tx ty tz qx qy qz qw\n")
        for s, T, q in zip(stamps, poses, q_wxyz):
            t = T[:3, 3]
            vals = (t[0], t[1], t[2], q[1], q[2], q[3], q[0])
            f.write(f"{s:.9f} " + " ".join(f"{v:.12e}" for v in vals) + "\n")
    return path


def read_tum_traj(path: str | os.PathLike) -> Tuple[np.ndarray, np.ndarray]:
    """Read a TUM trajectory -> (stamps (N,) seconds float64, poses (N, 4, 4) float64).

    Blank lines and ``#`` comments are skipped; any other line must hold exactly 8 numbers.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"TUM trajectory not found: {path}")
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 8:
            raise ValueError(f"{path}:{lineno}: expected 8 numbers, got {len(parts)}")
        try:
            rows.append([float(v) for v in parts])
        except ValueError:
            raise ValueError(f"{path}:{lineno}: non-numeric value") from None
    if not rows:
        return np.zeros(0), np.zeros((0, 4, 4))
    a = np.asarray(rows, dtype=np.float64)
    q_wxyz = a[:, [7, 4, 5, 6]]
    norms = np.linalg.norm(q_wxyz, axis=1)
    if np.any(norms < 1e-9):
        raise ValueError(f"{path}: zero quaternion at data row {int(np.argmin(norms)) + 1}")
    poses = np.tile(np.eye(4), (len(a), 1, 1))
    poses[:, :3, :3] = quat_to_matrix_np(q_wxyz / norms[:, None])
    poses[:, :3, 3] = a[:, 1:4]
    return a[:, 0].copy(), poses


# ---------------------------------------------------------------------------------------------
# trajectory errors
# ---------------------------------------------------------------------------------------------


def _check_pair(poses_gt: np.ndarray, poses_est: np.ndarray) -> Tuple[np.ndarray, np.ndarray]:
    gt = _as_trajectory(poses_gt, "poses_gt")
    est = _as_trajectory(poses_est, "poses_est")
    if gt.shape != est.shape:
        raise ValueError(f"poses_gt {gt.shape} and poses_est {est.shape} differ in length")
    return gt, est


def path_distances(poses: np.ndarray) -> np.ndarray:
    """(N, 4, 4) -> (N,) cumulative travelled distance (m), starting at 0 (devkit)."""
    t = np.asarray(poses, dtype=np.float64)[:, :3, 3]
    steps = np.linalg.norm(np.diff(t, axis=0), axis=1)
    return np.concatenate(([0.0], np.cumsum(steps)))


def kitti_drift(poses_gt: np.ndarray, poses_est: np.ndarray,
                lengths: Sequence[float] = protocol.KITTI_DRIFT_SEGMENTS_M,
                step: int = 10) -> Dict[str, object]:
    """KITTI odometry benchmark drift, as the devkit's ``evaluate_odometry.cpp``.

    For every first frame 0, step, 2 step, ... and every segment length L, the last frame is the
    first one whose ground-truth path distance exceeds dist[first] + L (strictly); segments that
    run past the end are skipped. The error of a segment is
    ``E = (P_est_f^-1 P_est_l)^-1 (P_gt_f^-1 P_gt_l)`` with translational error ||t(E)|| / L and
    rotational error angle(E) / L. (The devkit's order; ``(dGT^-1 dEST)`` has the same norms.)
    The official benchmark evaluates camera-frame poses (the ``poses/XX.txt`` frame).

    Args:
        poses_gt, poses_est: (N, 4, 4) trajectories of equal length.
        lengths: segment lengths (m), default ``protocol.KITTI_DRIFT_SEGMENTS_M``.
        step: first-frame stride (the devkit's 10 frames = 1 s at 10 Hz).
    Returns:
        dict with
          ``t_err_pct`` (mean translational error, %), ``r_err_deg_per_100m``,
          ``segments`` (number of segments averaged), ``valid`` (segments > 0),
          ``reason`` (why not valid, else ''), ``path_length_m`` (ground truth),
          ``per_length``: {L: {'t_err_pct', 'r_err_deg_per_100m', 'segments'}} for the lengths
          with at least one segment, ``ate_rmse_m`` (unaligned ATE, the fallback for short runs).
        Drift values are NaN only when ``valid`` is False (trajectory shorter than min(lengths)).
    """
    gt, est = _check_pair(poses_gt, poses_est)
    if step < 1:
        raise ValueError(f"step must be >= 1, got {step}")
    lengths = [float(L) for L in lengths]
    if not lengths or min(lengths) <= 0:
        raise ValueError(f"segment lengths must be positive, got {lengths}")
    dist = path_distances(gt) if len(gt) else np.zeros(0)
    n = len(gt)
    firsts, lasts, seg_len = [], [], []
    for first in range(0, n, step):
        for L in lengths:
            last = int(np.searchsorted(dist, dist[first] + L, side="right"))
            if last >= n:
                continue
            firsts.append(first)
            lasts.append(last)
            seg_len.append(L)
    out: Dict[str, object] = {
        "segments": len(firsts),
        "path_length_m": float(dist[-1]) if n else 0.0,
        "ate_rmse_m": ate_rmse(gt, est) if n else math.nan,
        "per_length": {},
    }
    if not firsts:
        out.update(t_err_pct=math.nan, r_err_deg_per_100m=math.nan, valid=False,
                   reason=(f"trajectory too short for drift: ground-truth path "
                           f"{out['path_length_m']:.1f} m < shortest segment {min(lengths):g} m; "
                           f"use ate_rmse_m"))
        return out
    f = np.asarray(firsts)
    l_ = np.asarray(lasts)
    L = np.asarray(seg_len)
    d_gt = invert_transform(gt[f]) @ gt[l_]
    d_est = invert_transform(est[f]) @ est[l_]
    E = invert_transform(d_est) @ d_gt
    t_err = np.linalg.norm(E[:, :3, 3], axis=1) / L
    r_err = np.atleast_1d(rre_deg(E, np.eye(4))) / L  # angle(E), degrees per metre
    out.update(t_err_pct=float(100.0 * t_err.mean()),
               r_err_deg_per_100m=float(100.0 * r_err.mean()), valid=True, reason="")
    for length in lengths:
        m = L == length
        if m.any():
            out["per_length"][length] = {
                "t_err_pct": float(100.0 * t_err[m].mean()),
                "r_err_deg_per_100m": float(100.0 * r_err[m].mean()),
                "segments": int(m.sum()),
            }
    return out


def umeyama_alignment(src: np.ndarray, dst: np.ndarray, with_scale: bool = False
                      ) -> Tuple[np.ndarray, float]:
    """Least-squares similarity (Umeyama 1991) that maps src points onto dst points.

    Args:
        src, dst: (N, 3) corresponding points, N >= 3 (non-degenerate).
        with_scale: also estimate a scale (Sim(3)); otherwise SE(3) with scale 1.
    Returns:
        (T (4, 4) with the rotation and translation, scale s) such that
        dst ~= s R src + t. (T[:3, :3] = R, T[:3, 3] = t; the scale is not folded into T.)
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 3:
        raise ValueError(f"src {src.shape} and dst {dst.shape} must both be (N, 3)")
    if len(src) < 3:
        raise ValueError(f"Umeyama alignment needs at least 3 points, got {len(src)}")
    mu_s, mu_d = src.mean(0), dst.mean(0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    U, D, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    var_s = float((xs ** 2).sum() / len(src))
    s = float(np.trace(np.diag(D) @ S) / var_s) if with_scale and var_s > 0 else 1.0
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mu_d - s * R @ mu_s
    return T, s


def ate_rmse(poses_gt: np.ndarray, poses_est: np.ndarray, align: bool = False) -> float:
    """Absolute trajectory error: RMSE of the position differences (m).

    Args:
        poses_gt, poses_est: (N, 4, 4) trajectories of equal length, in the same frame (both
            starting at identity needs no alignment).
        align: first align the estimated positions to the ground truth with a Umeyama SE(3)
            fit (as ``evo_ape -a``); needs N >= 3.
    Returns:
        the RMSE in metres (NaN for empty trajectories).
    """
    gt, est = _check_pair(poses_gt, poses_est)
    if len(gt) == 0:
        return math.nan
    p_gt, p_est = gt[:, :3, 3], est[:, :3, 3]
    if align:
        T, _ = umeyama_alignment(p_est, p_gt)
        p_est = p_est @ T[:3, :3].T + T[:3, 3]
    return float(np.sqrt(np.mean(np.sum((p_est - p_gt) ** 2, axis=1))))


def trajectory_plot(path: str | os.PathLike, poses_gt: Optional[np.ndarray],
                    poses_est: Union[np.ndarray, Mapping[str, np.ndarray], None],
                    title: str = "", axes: Tuple[int, int] = (0, 2)) -> Path:
    """Top-down plot of trajectories as a PNG.

    Args:
        path: output .png path.
        poses_gt: (N, 4, 4) ground truth, or None.
        poses_est: (M, 4, 4) estimate, or {name: (M_k, 4, 4)} for several, or None.
        title: figure title.
        axes: which position components to plot: (0, 2) = x / z (KITTI camera frame, the
            default), (0, 1) = x / y (LiDAR / ROS frames).
    """
    if len(axes) != 2 or not all(a in (0, 1, 2) for a in axes) or axes[0] == axes[1]:
        raise ValueError(f"axes must be two different indices in 0..2, got {axes}")
    curves: Dict[str, np.ndarray] = {}
    if poses_gt is not None:
        curves["ground truth"] = _as_trajectory(poses_gt, "poses_gt")
    if isinstance(poses_est, Mapping):
        for k, v in poses_est.items():
            curves[str(k)] = _as_trajectory(v, str(k))
    elif poses_est is not None:
        curves["estimate"] = _as_trajectory(poses_est, "poses_est")
    if not curves:
        raise ValueError("trajectory_plot: nothing to plot")
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = "xyz"
    fig, ax = plt.subplots(figsize=(6, 6), constrained_layout=True)
    for name, P in curves.items():
        style = dict(color="k", ls="--", lw=1.5) if name == "ground truth" else dict(lw=1.2)
        ax.plot(P[:, axes[0], 3], P[:, axes[1], 3], label=name, **style)
        if len(P):
            ax.plot(P[0, axes[0], 3], P[0, axes[1], 3], "o", color="g", ms=4)
    ax.set_xlabel(f"{names[axes[0]]} (m)")
    ax.set_ylabel(f"{names[axes[1]]} (m)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    if title:
        ax.set_title(title)
    return save_figure(fig, path)
