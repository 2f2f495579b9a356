"""SE(3) in numpy: the single home for rotation, transform, Lie-group, deskewing and
pose-covariance maths.

Conventions:
    * quaternions are (w, x, y, z), Hamilton product, unit norm for rotations (ROS messages
      order theirs x, y, z, w: the conversions say so where they take one);
    * a transform T (4 x 4) maps points p -> R p + t; arrays are float64 (..., 4, 4);
    * twists are (6,) (v_x, v_y, v_z, w_x, w_y, w_z);
    * pose covariances are 6 x 6 in ROS order (x, y, z, rotX, rotY, rotZ), as a perturbation
      of the pose in its parent frame: p' = p + dp, R' = exp(dtheta) R (what
      nav_msgs/Odometry's pose covariance in header.frame_id means).

numpy only, so the ROS-free core (odometry, data, metrics, the node's glue) loads without
torch; the differentiable torch half is ``regformer_ros.model.quaternion``.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Optional, Sequence, Tuple

import numpy as np

# ---------------------------------------------------------------------------------------------
# numpy (float64, for poses, metrics and I/O)
# ---------------------------------------------------------------------------------------------


def matrix_to_quat_np(R: np.ndarray) -> np.ndarray:
    """(..., 3, 3) -> (..., 4) unit quaternions (w, x, y, z) with w >= 0."""
    R = np.asarray(R, dtype=np.float64)
    flat = R.reshape(-1, 3, 3)
    out = np.empty((flat.shape[0], 4))
    for i, m in enumerate(flat):
        tr = m[0, 0] + m[1, 1] + m[2, 2]
        if tr > 0:
            s = math.sqrt(tr + 1.0) * 2
            q = (0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s)
        elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
            s = math.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2]) * 2
            q = ((m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s)
        elif m[1, 1] > m[2, 2]:
            s = math.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2]) * 2
            q = ((m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s)
        else:
            s = math.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1]) * 2
            q = ((m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s)
        q = np.asarray(q)
        q /= np.linalg.norm(q)
        out[i] = q if q[0] >= 0 else -q
    return out.reshape(R.shape[:-2] + (4,))


def quat_to_matrix_np(q: np.ndarray) -> np.ndarray:
    """(..., 4) quaternions (w, x, y, z), normalised here -> (..., 3, 3).

    The same expression, term for term, as ``model.quaternion.quat_to_matrix``.
    """
    q = np.asarray(q, dtype=np.float64)
    q = q / np.maximum(np.sqrt((q * q).sum(-1, keepdims=True)), 1e-12)
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.stack(
        (
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ),
        axis=-1,
    ).reshape(q.shape[:-1] + (3, 3))


def make_transform(R: np.ndarray | None = None, t: np.ndarray | None = None) -> np.ndarray:
    """Build a 4 x 4 transform from a 3 x 3 rotation and a 3-vector (identity where omitted)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def invert_transform(T: np.ndarray) -> np.ndarray:
    """Closed-form inverse of (..., 4, 4) rigid transforms."""
    T = np.asarray(T, dtype=np.float64)
    R = T[..., :3, :3]
    t = T[..., :3, 3]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3] = -(Rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def euler_to_matrix(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """R = Rz(yaw) Ry(pitch) Rx(roll) (radians), the ROS / REP-103 convention."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    Rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    Ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    Rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return Rz @ Ry @ Rx


def yaw_transform(degrees: float) -> np.ndarray:
    """(4, 4) rotation about z by ``degrees``, no translation."""
    return make_transform(euler_to_matrix(0.0, 0.0, math.radians(degrees)))


def matrix_to_yaw(R: np.ndarray) -> float:
    """Yaw (radians) of a rotation matrix in the Rz Ry Rx convention."""
    return math.atan2(R[1, 0], R[0, 0])


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix, degrees, with the arccos argument clipped to [-1, 1]."""
    c = (np.trace(R) - 1.0) / 2.0
    return math.degrees(math.acos(float(np.clip(c, -1.0, 1.0))))


def transform_points_np(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4 x 4 transform to (N, 3) points."""
    return p @ T[:3, :3].T + T[:3, 3]


# ---------------------------------------------------------------------------------------------
# Lie group: exp / log, twists, frames
# ---------------------------------------------------------------------------------------------

def extrinsic_matrix(translation: Sequence[float] = (0.0, 0.0, 0.0),
                     rotation: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """LiDAR -> base transform E from a translation and a rotation.

    Args:
        translation: (3,) x, y, z of the LiDAR origin in the base frame, metres.
        rotation: (3,) roll, pitch, yaw in radians (R = Rz(yaw) Ry(pitch) Rx(roll), REP-103),
            or (4,) a quaternion in ROS order x, y, z, w (normalised here; must not be zero).
    Returns:
        (4, 4) float64 E with ``p_base = E @ p_lidar``.
    Raises:
        ValueError: wrong lengths, non-finite values or a zero quaternion.
    """
    t = np.asarray(translation, dtype=np.float64).reshape(-1)
    r = np.asarray(rotation, dtype=np.float64).reshape(-1)
    if t.shape != (3,):
        raise ValueError(f"extrinsic translation needs 3 values (x, y, z), got {len(t)}")
    if not (np.isfinite(t).all() and np.isfinite(r).all()):
        raise ValueError("extrinsic values must be finite")
    if r.shape == (3,):
        R = euler_to_matrix(float(r[0]), float(r[1]), float(r[2]))
    elif r.shape == (4,):
        n = float(np.linalg.norm(r))
        if n < 1e-9:
            raise ValueError("extrinsic quaternion is zero")
        x, y, z, w = r / n
        R = quat_to_matrix_np(np.array([w, x, y, z]))
    else:
        raise ValueError(f"extrinsic rotation needs 3 values (roll, pitch, yaw) or 4 "
                         f"(quaternion x, y, z, w), got {len(r)}")
    return make_transform(R, t)


def conjugate(T: np.ndarray, E: np.ndarray) -> np.ndarray:
    """(..., 4, 4) T expressed in the LiDAR frame -> ``E T E^-1`` expressed in the base frame."""
    return E @ np.asarray(T, dtype=np.float64) @ invert_transform(E)


def so3_log(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> (3,) rotation vector (axis * angle, angle in [0, pi])."""
    c = float(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0))
    angle = math.acos(c)
    w = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-6:
        return 0.5 * w  # sin(a)/a -> 1
    if math.pi - angle < 1e-4:
        # Near pi the antisymmetric part vanishes: take the axis from R + I.
        M = (R + np.eye(3)) / 2.0
        k = int(np.argmax(np.diag(M)))
        axis = M[:, k] / math.sqrt(max(M[k, k], 1e-12))
        axis /= np.linalg.norm(axis)
        if np.dot(axis, w) < 0:
            axis = -axis
        return axis * angle
    return w * (angle / (2.0 * math.sin(angle)))


def skew(v: np.ndarray) -> np.ndarray:
    """(3,) -> (3, 3) cross-product matrix: skew(v) @ p = v x p."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def se3_log(T: np.ndarray) -> np.ndarray:
    """(4, 4) rigid transform -> (6,) twist coordinates (v_x, v_y, v_z, w_x, w_y, w_z).

    The inverse of the exponential map: ``T = exp(hat(xi))`` with xi = (v, w).
    """
    T = np.asarray(T, dtype=np.float64)
    w = so3_log(T[:3, :3])
    t = T[:3, 3]
    a = float(np.linalg.norm(w))
    W = skew(w)
    if a < 1e-6:
        V_inv = np.eye(3) - 0.5 * W + W @ W / 12.0
    else:
        half = a / 2.0
        coef = (1.0 - half * math.cos(half) / math.sin(half)) / (a * a)
        V_inv = np.eye(3) - 0.5 * W + coef * (W @ W)
    return np.concatenate([V_inv @ t, w])


def twist_from_relative(T_rel: np.ndarray, dt_s: float) -> np.ndarray:
    """(4, 4) relative motion over ``dt_s`` seconds -> (6,) body twist (linear, angular).

    ``T_rel`` maps the child frame at the newer time into the child frame at the older time
    (pose_new = pose_old @ T_rel); the result is expressed in the child frame.
    """
    if not dt_s > 0:
        raise ValueError(f"twist needs a positive time step, got {dt_s}")
    return se3_log(T_rel) / float(dt_s)


def so3_exp(w: np.ndarray) -> np.ndarray:
    """(3,) rotation vector -> (3, 3) rotation (Rodrigues)."""
    w = np.asarray(w, dtype=np.float64)
    a = float(np.linalg.norm(w))
    W = skew(w)
    if a < 1e-9:
        return np.eye(3) + W
    return np.eye(3) + math.sin(a) / a * W + (1.0 - math.cos(a)) / (a * a) * (W @ W)


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """(6,) twist coordinates (v, w) -> (4, 4) rigid transform; the inverse of se3_log."""
    xi = np.asarray(xi, dtype=np.float64)
    v, w = xi[:3], xi[3:]
    a = float(np.linalg.norm(w))
    W = skew(w)
    if a < 1e-6:
        V = np.eye(3) + 0.5 * W + (W @ W) / 6.0
    else:
        V = (np.eye(3) + (1.0 - math.cos(a)) / (a * a) * W
             + (a - math.sin(a)) / (a ** 3) * (W @ W))
    T = np.eye(4)
    T[:3, :3] = so3_exp(w)
    T[:3, 3] = V @ v
    return T


# ---------------------------------------------------------------------------------------------
# Deskewing: each point of a sweep moved to one reference time under a constant body twist
# (``Odometry`` deskews clouds with per-point times; the simulator makes rolling-shutter sweeps)
# ---------------------------------------------------------------------------------------------


def sweep_mid(times: np.ndarray) -> float:
    """Seconds from the stamp to the middle of the sweep that ``times`` (N,) span."""
    return 0.5 * float(times.min() + times.max())


def motion_compensate(points: np.ndarray, times: np.ndarray, xi: np.ndarray) -> np.ndarray:
    """Move each point to the scan's reference time under a constant body twist (deskew).

    A point measured ``t`` seconds after the reference time was seen from the pose
    ``P(ref) exp(t xi)``; in the reference frame it is ``exp(t xi) p``.

    Args:
        points: (N, 3) points in the sensor frame at their own times.
        times: (N,) seconds from the reference time (negative = before it).
        xi: (6,) body twist (v m/s, w rad/s) in the sensor frame (``se3_log(inc) / dt``).
    Returns:
        (N, 3) float32 points in the frame at the reference time.
    """
    p = np.asarray(points, dtype=np.float32)[:, :3]
    t = np.asarray(times, dtype=np.float64).reshape(-1)
    v, w = np.asarray(xi[:3], dtype=np.float64), np.asarray(xi[3:], dtype=np.float64)
    a = float(np.linalg.norm(w))
    if a < 1e-9:
        return p + (t[:, None] * v).astype(np.float32)
    # exp(t xi) p = R(t) p + V(t) t v with R = I + sin K + (1 - cos) K^2 (Rodrigues, K the
    # skew matrix of the unit axis) and V t v = t (v + c1 K v + c2 K^2 v): per-point scalars on
    # fixed vectors, so two small matrix products instead of four cross products. The
    # scalars in float64, the products in float32 (the points' own precision).
    K = skew(w / a)
    K2 = K @ K
    th = t * a
    s, c = np.sin(th), np.cos(th)
    with np.errstate(invalid="ignore", divide="ignore"):
        big = np.abs(th) > 1e-9
        c1 = np.where(big, (1.0 - c) / th, 0.5 * th)
        c2 = np.where(big, (th - s) / th, th * th / 6.0)
    out = p + s.astype(np.float32)[:, None] * (p @ K.T.astype(np.float32))
    out += (1.0 - c).astype(np.float32)[:, None] * (p @ K2.T.astype(np.float32))
    sc = np.stack([t, t * c1, t * c2], 1).astype(np.float32)           # (N, 3)
    out += sc @ np.stack([v, K @ v, K2 @ v]).astype(np.float32)       # (3, 3)
    return out


# ---------------------------------------------------------------------------------------------
# pose covariances (ROS order, parent-frame perturbation; see the module docstring)
# ---------------------------------------------------------------------------------------------


def perturb(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    """(4, 4) pose, (6,) (dp, dtheta) -> the perturbed pose (parent-frame perturbation)."""
    out = np.array(T, dtype=np.float64)
    out[:3, :3] = so3_exp(delta[3:]) @ out[:3, :3]
    out[:3, 3] = out[:3, 3] + delta[:3]
    return out


def pose_difference(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(6,) (dp, dtheta) with ``A = perturb(B, delta)`` (exact inverse of :func:`perturb`)."""
    return np.concatenate([A[:3, 3] - B[:3, 3], so3_log(A[:3, :3] @ B[:3, :3].T)])


def _jacobian(f: Callable[[np.ndarray], np.ndarray], X: np.ndarray, h: float = 1e-6
              ) -> np.ndarray:
    Y = f(X)
    J = np.empty((6, 6))
    for k in range(6):
        d = np.zeros(6)
        d[k] = h
        J[:, k] = (pose_difference(f(perturb(X, d)), Y)
                   - pose_difference(f(perturb(X, -d)), Y)) / (2 * h)
    return J


def compose_covariance(P: np.ndarray, cov_P: np.ndarray, T: np.ndarray, cov_T: np.ndarray
                       ) -> np.ndarray:
    """Covariance of ``P @ T`` (6, 6) from independent covariances of P and of T.

    ``cov_P`` perturbs P in the odom frame; ``cov_T`` perturbs T in P's frame (the target
    frame of a relative pose), both in ROS order.
    """
    J_P = _jacobian(lambda X: X @ T, P)
    J_T = _jacobian(lambda X: P @ X, T)
    out = J_P @ cov_P @ J_P.T + J_T @ cov_T @ J_T.T
    return 0.5 * (out + out.T)


def covariance_in_frame(A: np.ndarray, cov_X: np.ndarray) -> np.ndarray:
    """Covariance of ``A^-1 @ X`` (6, 6) from that of X (perturbed in the parent frame, ROS
    order), A fixed: the perturbation rotated into A's frame (an odom-frame pose covariance as
    that of the motion from A)."""
    R = np.asarray(A, dtype=np.float64)[:3, :3]
    B = np.zeros((6, 6))
    B[:3, :3] = B[3:, 3:] = R.T
    out = B @ np.asarray(cov_X, dtype=np.float64) @ B.T
    return 0.5 * (out + out.T)


def propagate_covariance(f: Callable[[np.ndarray], np.ndarray], X: np.ndarray,
                         cov: np.ndarray) -> np.ndarray:
    """Covariance (6, 6) of the pose ``f(X)`` from that of the (4, 4) pose X (both perturbed
    in the parent frame, ROS order), to first order (numerical Jacobian)."""
    J = _jacobian(f, np.asarray(X, dtype=np.float64))
    out = J @ np.asarray(cov, dtype=np.float64) @ J.T
    return 0.5 * (out + out.T)


def conjugate_covariance(T: np.ndarray, cov: np.ndarray, E: np.ndarray,
                         left: Optional[np.ndarray] = None,
                         right: Optional[np.ndarray] = None) -> np.ndarray:
    """Covariance of ``E L T R E^-1`` from that of T (the LiDAR -> base change of frame; L and
    R (4, 4) fixed, identity when None: a mid-sweep motion moved to the scans' stamps)."""
    E_inv = invert_transform(E)
    A = E if left is None else E @ left
    B = E_inv if right is None else right @ E_inv
    return propagate_covariance(lambda X: A @ X @ B, T, cov)


def covariance_upper_bound(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """The smallest change of B (6, 6) that is at least both A and B in the PSD order:
    ``B + (A - B)_+`` (the positive part of A - B), so that ``C - A`` and ``C - B`` are PSD."""
    D = 0.5 * ((A - B) + (A - B).T)
    w, V = np.linalg.eigh(D)
    C = B + (V * np.clip(w, 0.0, None)) @ V.T
    return 0.5 * (C + C.T)


def covariance_diagonal(name: str, values) -> np.ndarray:
    """Six variances (x y z rotX rotY rotZ, ROS order) -> (6,) float64 array; the one check
    of a covariance diagonal given as a setting (odometry's, the node's parameters).
    Raises ValueError naming ``name`` unless they are 6 finite non-negative values."""
    d = np.asarray(values, dtype=np.float64).reshape(-1)
    if d.shape != (6,) or not np.isfinite(d).all() or (d < 0).any():
        raise ValueError(f"{name} needs 6 finite non-negative values, got {d.tolist()}")
    return d


def largest_sigmas(cov: np.ndarray) -> Tuple[float, float]:
    """(6, 6) pose covariance (ROS order) -> (largest translation sigma in metres, largest
    rotation sigma in degrees): the square roots of its blocks' largest eigenvalues."""
    cov = np.asarray(cov, dtype=np.float64)
    wt = float(np.linalg.eigvalsh(cov[:3, :3]).max())
    wr = float(np.linalg.eigvalsh(cov[3:, 3:]).max())
    return math.sqrt(max(wt, 0.0)), math.degrees(math.sqrt(max(wr, 0.0)))


def floor_covariance(cov: np.ndarray, floor: Sequence[float]) -> np.ndarray:
    """Raise the diagonal of ``cov`` to at least ``floor`` (6,) by adding a diagonal (PSD)."""
    cov = np.array(cov, dtype=np.float64)
    d = np.diag(cov)
    cov[np.diag_indices(6)] = d + np.clip(np.asarray(floor, dtype=np.float64) - d, 0.0, None)
    return cov


def check_transform(T: Any, tol: float = 1e-3) -> Optional[str]:
    """Why ``T`` is not a usable rigid transform (None when it is)."""
    try:
        T = np.asarray(T, dtype=np.float64)
    except (TypeError, ValueError):
        return f"registration returned a non-numeric transform ({type(T).__name__})"
    if T.shape != (4, 4):
        return f"registration returned shape {T.shape}, expected (4, 4)"
    if not np.isfinite(T).all():
        return "registration returned a non-finite transform"
    R = T[:3, :3]
    if not np.allclose(T[3], (0.0, 0.0, 0.0, 1.0), atol=tol):
        return "registration returned a transform whose last row is not (0, 0, 0, 1)"
    if np.abs(R.T @ R - np.eye(3)).max() > tol or np.linalg.det(R) < 0:
        return "registration returned a rotation that is not orthonormal"
    return None


def orthonormalize(T: np.ndarray) -> np.ndarray:
    """Project the rotation block back onto SO(3) (stops round-off drift over long runs)."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] = -U[:, -1]
        R = U @ Vt
    out = T.copy()
    out[:3, :3] = R
    return out
