"""Quaternion / SE(3) helpers against scipy and closed forms."""
import numpy as np
import torch
from scipy.spatial.transform import Rotation

from regformer_ros import geometry as g
from regformer_ros.model import quaternion as gq


def _rand_quats(n, seed=0):
    q = Rotation.random(n, random_state=seed).as_quat()  # x y z w
    return np.concatenate([q[:, 3:], q[:, :3]], 1)       # w x y z


def test_quat_to_matrix_matches_scipy():
    q = _rand_quats(50)
    R = gq.quat_to_matrix(torch.tensor(q)).numpy()
    R_ref = Rotation.from_quat(np.concatenate([q[:, 1:], q[:, :1]], 1)).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-12)


def test_matrix_to_quat_round_trip_and_hemisphere():
    q = _rand_quats(50, 1)
    R = g.quat_to_matrix_np(q)
    q2 = g.matrix_to_quat_np(R)
    assert (q2[:, 0] >= 0).all()
    sign = np.sign((q * q2).sum(1))[:, None]
    np.testing.assert_allclose(q2 * sign, q, atol=1e-10)
    np.testing.assert_allclose(g.quat_to_matrix_np(q2), R, atol=1e-10)


def test_quat_mul_is_rotation_composition():
    a, b = torch.tensor(_rand_quats(20, 2)), torch.tensor(_rand_quats(20, 3))
    Rab = gq.quat_to_matrix(gq.quat_mul(a, b))
    np.testing.assert_allclose(Rab.numpy(), (gq.quat_to_matrix(a) @ gq.quat_to_matrix(b)).numpy(), atol=1e-12)


def test_conj_inverts_and_rotate_matches_matrix():
    q = torch.tensor(_rand_quats(10, 4))
    ident = gq.quat_mul(q, gq.quat_conj(q))
    np.testing.assert_allclose(ident.numpy(), np.tile([1.0, 0, 0, 0], (10, 1)), atol=1e-12)
    p = torch.randn(10, 7, 3, dtype=torch.float64)
    ref = p @ gq.quat_to_matrix(q).transpose(1, 2)
    np.testing.assert_allclose(gq.quat_rotate(q, p).numpy(), ref.numpy(), atol=1e-12)


def test_refinement_composition_matches_4x4_product():
    """q_l = dq q_{l+1}; t_l = dq t_{l+1} dq^-1 + dt  ==  T(dq, dt) @ T(q_{l+1}, t_{l+1})."""
    dq, q = torch.tensor(_rand_quats(8, 5)), torch.tensor(_rand_quats(8, 6))
    dt, t = torch.randn(8, 3, dtype=torch.float64), torch.randn(8, 3, dtype=torch.float64)
    qc, tc = gq.compose_qt(dq, dt, q, t)
    ref = gq.qt_to_matrix(dq, dt) @ gq.qt_to_matrix(q, t)
    np.testing.assert_allclose(gq.qt_to_matrix(qc, tc).numpy(), ref.numpy(), atol=1e-12)


def test_invert_transform_and_euler():
    R = g.euler_to_matrix(0.1, -0.2, 0.3)
    R_ref = Rotation.from_euler("ZYX", [0.3, -0.2, 0.1]).as_matrix()
    np.testing.assert_allclose(R, R_ref, atol=1e-12)
    T = g.make_transform(R, [1.0, -2.0, 3.0])
    np.testing.assert_allclose(g.invert_transform(T) @ T, np.eye(4), atol=1e-12)


def test_weighted_alignment_recovers_a_transform_and_ignores_zero_weight_outliers():
    from regformer_ros.model.quaternion import quat_normalize, quat_rotate, weighted_alignment
    gen = torch.Generator().manual_seed(0)
    q = quat_normalize(torch.randn(4, 4, generator=gen))
    q = q * torch.where(q[:, :1] < 0, -1.0, 1.0)
    t = 5 * torch.randn(4, 3, generator=gen)
    a = 10 * torch.randn(4, 200, 3, generator=gen)
    b = quat_rotate(q, a) + t.unsqueeze(1)
    b[:, :50] += 30 * torch.randn(4, 50, 3, generator=gen)   # outliers ...
    w = torch.ones(4, 200)
    w[:, :50] = 0                                            # ... with zero weight
    qe, te = weighted_alignment(a, b, w)
    assert torch.allclose(qe, q, atol=1e-5) and torch.allclose(te, t, atol=1e-4)
    # with the outliers weighted in, the estimate moves away
    qo, _ = weighted_alignment(a, b, torch.ones(4, 200))
    assert (qo - q).abs().max() > 1e-2
    # identical point sets: the identity
    qi, ti = weighted_alignment(a, a, torch.ones(4, 200))
    assert torch.allclose(qi, torch.tensor([1.0, 0, 0, 0]).expand(4, 4), atol=1e-6)
    assert ti.abs().max() < 1e-4
    # gradients are finite
    a.requires_grad_(True)
    qe, te = weighted_alignment(a, b, w)
    (qe.sum() + te.sum()).backward()
    assert torch.isfinite(a.grad).all()


def test_weighted_alignment_has_finite_gradients_on_degenerate_rows():
    """One point, coincident points and two points have no (unique) rotation: identity, the
    centroid translation, and finite gradients (the old where-fallback let 0 x NaN through)."""
    from regformer_ros.model.quaternion import weighted_alignment
    gen = torch.Generator().manual_seed(1)
    a = torch.randn(4, 30, 3, generator=gen, dtype=torch.float64) * 5
    b = a + torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
    w = torch.ones(4, 30, dtype=torch.float64)
    w[0, 1:] = 0                                  # one point
    a = a.clone()
    a[1] = a[1, :1].expand(30, 3)                 # coincident points
    b[1] = a[1] + 1.0
    w[2, 2:] = 0                                  # two points
    a.requires_grad_(True)
    wg = w.clone().requires_grad_(True)
    q, t = weighted_alignment(a, b, wg)
    (q.sum() + t.sum()).backward()
    assert torch.isfinite(a.grad).all() and torch.isfinite(wg.grad).all()
    ident = torch.tensor([1.0, 0, 0, 0], dtype=torch.float64)
    for row in range(3):
        assert torch.allclose(q[row], ident), row
    assert torch.allclose(t[0], b[0, 0] - a[0, 0].detach())
    assert torch.allclose(t[1], torch.ones(3, dtype=torch.float64))
    # the supported row is still solved exactly (translation only here)
    assert torch.allclose(q[3], ident, atol=1e-9)
    assert torch.allclose(t[3], torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64), atol=1e-6)


def test_numpy_quaternions_match_the_torch_half_bit_for_bit():
    q = _rand_quats(50, 7) * 3.0                           # not normalised: both normalise
    np.testing.assert_array_equal(g.quat_to_matrix_np(q),
                                  gq.quat_to_matrix(torch.tensor(q)).numpy())


def test_the_ros_free_core_loads_without_torch():
    """geometry, odometry, pipeline, refinement, data I/O and metrics are numpy-only: torch
    is confined to model/ and the network half (registrar, compiled, training)."""
    import subprocess
    import sys

    code = ("import sys; import regformer_ros.geometry, regformer_ros.odometry.odometry, "
            "regformer_ros.registration.pipeline, regformer_ros.registration.refine, "
            "regformer_ros.odometry.slot, regformer_ros.odometry.stats, regformer_ros.ros.pointcloud2, "
            "regformer_ros.data.kitti, regformer_ros.data.bag, regformer_ros.data.simulate, "
            "regformer_ros.data.pseudo, regformer_ros.metrics; "
            "print(sorted(m for m in sys.modules if m == 'torch' or m.startswith('torch.')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout[:300]


def test_conjugate_covariance_with_stamp_corrections_matches_sampled_poses():
    """The covariance of E L T R E^-1 (the mid-sweep motion T moved to the scans' stamps by L
    and R, then into the base frame) is that of sampled poses, to first order."""
    rng = np.random.default_rng(3)
    T = g.make_transform(g.euler_to_matrix(0.01, -0.02, 0.3), [4.0, 0.5, 0.1])
    E = g.make_transform(g.euler_to_matrix(0.02, 0.01, 1.2), [1.4, -0.2, 1.7])
    L = g.se3_exp(np.array([-0.5, 0.0, 0.0, 0.0, 0.0, -0.02]))
    R = g.se3_exp(np.array([3.0, 1.0, 0.0, 0.0, 0.0, 0.03]))
    A = np.diag([4e-4, 1e-4, 2e-5, 1e-5, 2e-5, 4e-5])
    A[0, 5] = A[5, 0] = 1e-5
    cov = A
    L_chol = np.linalg.cholesky(cov)
    E_inv = g.invert_transform(E)
    Y = E @ L @ T @ R @ E_inv
    d = np.array([g.pose_difference(E @ L @ g.perturb(T, L_chol @ rng.normal(size=6)) @ R @ E_inv, Y)
                  for _ in range(20000)])
    want = np.cov(d.T)
    got = g.conjugate_covariance(T, cov, E, left=L, right=R)
    np.testing.assert_allclose(np.sqrt(np.diag(got)), np.sqrt(np.diag(want)), rtol=0.03)
    # without the corrections the lever arm of R (3 m here; a sweep's half is 0.5 m at 10 m/s) is missed
    plain = g.conjugate_covariance(T, cov, E)
    assert np.abs(np.sqrt(np.diag(plain)) / np.sqrt(np.diag(want)) - 1).max() > 0.03


def test_covariance_upper_bound_dominates_both():
    rng = np.random.default_rng(4)
    for _ in range(20):
        M, N = rng.normal(size=(2, 6, 6))
        A, B = M @ M.T, N @ N.T
        C = g.covariance_upper_bound(A, B)
        assert np.linalg.eigvalsh(C - A).min() >= -1e-9
        assert np.linalg.eigvalsh(C - B).min() >= -1e-9
    np.testing.assert_allclose(g.covariance_upper_bound(A, A + np.eye(6)), A + np.eye(6))
