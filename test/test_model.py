"""The RegFormer network: shapes, masking, gradients, learning, save / load, determinism."""
import numpy as np
import pytest
import torch

from regformer_ros.cli.bench import synthetic_scan
from regformer_ros.geometry import euler_to_matrix, matrix_to_quat_np
from regformer_ros.model.loss import RegFormerLoss
from regformer_ros.model.regformer import RegFormer, RegFormerConfig
from regformer_ros.protocol import SENSOR_PRESETS, SensorConfig
from regformer_ros.registration.registrar import (InsufficientPointsError, Registrar, WeightsError,
                                     read_weights, save_weights)

TINY = SensorConfig(height=16, width=256, fov_up_deg=2.0, fov_down_deg=-24.8)


def pair(sensor, n, seed=0, yaw=0.1, t=(1.5, 0.2, 0.0)):
    """target scan, source scan and the ground truth T_ts mapping source into target."""
    tgt = synthetic_scan(n, sensor, seed)
    T = np.eye(4)
    T[:3, :3] = euler_to_matrix(0.0, 0.0, yaw)
    T[:3, 3] = t
    # p_t = R p_s + t  =>  p_s = R^T (p_t - t)
    src = ((tgt - T[:3, 3]) @ T[:3, :3]).astype(np.float32)
    return torch.from_numpy(src)[None], torch.from_numpy(tgt)[None], T


@pytest.fixture(scope="module")
def kitti_model():
    torch.manual_seed(0)
    return RegFormer(RegFormerConfig()).eval()


def test_full_resolution_shapes_and_unit_quaternions(kitti_model):
    src, tgt, _ = pair(SENSOR_PRESETS["kitti"], 60000)
    assert RegFormerConfig().grids() == [(16, 224), (8, 112), (4, 56), (4, 28)]
    with torch.no_grad():
        out = kitti_model(src, tgt)
    assert len(out.quats) == len(out.trans) == 4
    for q, t in zip(out.quats, out.trans):
        assert q.shape == (1, 4) and t.shape == (1, 3)
        assert torch.allclose(q.norm(dim=-1), torch.ones(1), atol=1e-5)
        assert torch.isfinite(q).all() and torch.isfinite(t).all()
    assert out.transform.shape == (1, 4, 4)


def test_cpu_determinism(kitti_model):
    src, tgt, _ = pair(SENSOR_PRESETS["kitti"], 30000, seed=3)
    with torch.no_grad():
        a = kitti_model(src, tgt).transform
        b = kitti_model(src, tgt).transform
    assert torch.equal(a, b)


def test_invalid_token_features_do_not_leak(kitti_model):
    """With the mask fixed, noise at invalid token positions changes nothing valid."""
    src, tgt, _ = pair(SENSOR_PRESETS["kitti"], 20000, seed=5)
    src = src[:, src[0, :, 1] > 0]  # half a scan: many invalid tokens and empty windows
    captured = {}

    def run(noise):
        hooks = []

        def embed_hook(mod, inp, out):
            tokens, xyz, valid = out
            if noise:
                g = torch.Generator().manual_seed(7)
                n = torch.randn(tokens.shape, generator=g) * 10
                tokens = tokens + n * (~valid).unsqueeze(-1)
            return tokens, xyz, valid

        def stage_hook(i):
            def h(mod, inp, out):
                captured.setdefault(noise, {})[i] = (out, inp[1])
            return h

        hooks.append(kitti_model.encoder.embed.register_forward_hook(embed_hook))
        for i, st in enumerate(kitti_model.encoder.stages):
            hooks.append(st.register_forward_hook(stage_hook(i)))
        try:
            with torch.no_grad():
                return kitti_model(src, tgt)
        finally:
            for h in hooks:
                h.remove()

    a, b = run(False), run(True)
    for i in range(4):
        (xa, va), (xb, vb) = captured[False][i], captured[True][i]
        assert torch.equal(va, vb)
        assert (~va).any() or i == 3
        assert torch.allclose(xa[va], xb[va], atol=1e-5), f"stage {i} valid tokens changed"
    assert torch.allclose(a.transform, b.transform, atol=1e-5)
    assert torch.isfinite(a.transform).all()


def test_near_empty_scan_gives_finite_output_and_registrar_refuses_empty(kitti_model):
    src, tgt, _ = pair(SENSOR_PRESETS["kitti"], 20000)
    with torch.no_grad():
        out = kitti_model(src[:, :5], tgt)
        out0 = kitti_model(torch.zeros(1, 10, 3), tgt)
    for o in (out, out0):
        assert all(torch.isfinite(q).all() for q in o.quats + o.trans)
    reg = Registrar(kitti_model, "cpu", min_points=100, trained=False)
    with pytest.raises(InsufficientPointsError):
        reg.register(np.zeros((0, 3), np.float32), tgt[0].numpy())
    with pytest.raises(InsufficientPointsError):
        reg.register(np.full((500, 3), np.nan, np.float32), tgt[0].numpy())
    with pytest.raises(ValueError):
        reg.register(np.zeros((10,)), tgt[0].numpy())


def tiny_cfg(**kw):
    return RegFormerConfig(sensor=TINY, dropout=0.0, **kw)


def gt_qt(T):
    return (torch.tensor(matrix_to_quat_np(T[:3, :3]), dtype=torch.float32)[None],
            torch.tensor(T[:3, 3], dtype=torch.float32)[None])


@pytest.mark.parametrize("solver", ["regress", "procrustes"])
def test_gradients_reach_every_parameter(solver):
    torch.manual_seed(0)
    model = RegFormer(tiny_cfg(pose_solver=solver)).train()
    loss_fn = RegFormerLoss(corr_weight=1.0 if solver == "procrustes" else 0.0)
    src, tgt, T = pair(TINY, 3000)
    out = model(src, tgt)
    assert len(out.matches) == (4 if solver == "procrustes" else 0)
    loss, stats = loss_fn(out.quats, out.trans, *gt_qt(T), out.matches)
    assert ("corr0" in stats) == (solver == "procrustes")
    loss.backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, f"no gradient: {dead}"
    assert loss_fn.k_t.grad is not None and loss_fn.k_r.grad is not None


def test_a_few_steps_reduce_the_loss():
    torch.manual_seed(0)
    model = RegFormer(tiny_cfg()).train()
    loss_fn = RegFormerLoss()
    opt = torch.optim.Adam(list(model.parameters()) + list(loss_fn.parameters()), lr=1e-3)
    src, tgt, T = pair(TINY, 3000, yaw=0.3, t=(3.0, -1.0, 0.1))
    q, t = gt_qt(T)
    losses = []
    for _ in range(25):
        out = model(src, tgt)
        loss, stats = loss_fn(out.quats, out.trans, q, t)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(stats["trans0"] + stats["rot0"])
    assert losses[-1] < 0.5 * losses[0], losses


def test_loss_hemisphere_and_weights():
    loss_fn = RegFormerLoss()
    q = torch.tensor([[0.9, 0.1, 0.3, 0.3]])
    q = q / q.norm()
    t = torch.zeros(1, 3)
    l1, s1 = loss_fn([q] * 4, [t] * 4, q, t)
    l2, s2 = loss_fn([q] * 4, [t] * 4, -q, t)
    assert s1["rot0"] == pytest.approx(0.0, abs=1e-6) and s2["rot0"] == pytest.approx(0.0, abs=1e-6)
    # with zero error the total is sum(w) * (k_t + k_r)
    assert l1.item() == pytest.approx(sum(loss_fn.level_weights) * (0.0 - 2.5), rel=1e-6)


def test_save_load_same_outputs_and_bad_files(tmp_path):
    torch.manual_seed(1)
    model = RegFormer(tiny_cfg(gather_k=8)).eval()
    path = tmp_path / "w.pt"
    save_weights(path, model, {"note": "test"})
    reg = Registrar.load(path, sensor=None)
    assert reg.trained and reg.model.cfg.gather_k == 8
    src, tgt, _ = pair(TINY, 3000)
    with torch.no_grad():
        ref = model(src, tgt).transform[0].double().numpy()
    res = reg.register(src[0].numpy(), tgt[0].numpy())
    np.testing.assert_allclose(res.transform, ref, atol=1e-6)
    assert res.levels.shape == (4, 4, 4)
    np.testing.assert_allclose(res.levels[-1], res.transform)

    with pytest.raises(WeightsError, match="not found"):
        Registrar.load(tmp_path / "missing.pt")
    trunc = tmp_path / "trunc.pt"
    trunc.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(WeightsError, match="truncated"):
        Registrar.load(trunc)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a torch file at all")
    with pytest.raises(WeightsError):
        Registrar.load(junk)
    other = tmp_path / "other.pt"
    blob = read_weights(path)
    blob["model"]["head.fc_q.weight"] = torch.zeros(4, 7)
    torch.save(blob, other)
    with pytest.raises(WeightsError, match="other shapes"):
        Registrar.load(other)
    blob = read_weights(path)
    del blob["model"]["head.fc_t.bias"]
    torch.save(blob, other)
    with pytest.raises(WeightsError, match="missing"):
        Registrar.load(other)
    torch.save({"hello": 1}, other)
    with pytest.raises(WeightsError, match="not a regformer_ros weight file"):
        Registrar.load(other)


def test_batched_forward_matches_single_pairs():
    torch.manual_seed(2)
    model = RegFormer(tiny_cfg()).eval()
    reg = Registrar(model, "cpu", min_points=10)
    a = pair(TINY, 3000, seed=1)
    b = pair(TINY, 2000, seed=2, yaw=-0.2)
    levels, _ = reg.register_batch([a[0][0].numpy(), b[0][0].numpy()], [a[1][0].numpy(), b[1][0].numpy()])
    for i, p in enumerate((a, b)):
        single = reg.register(p[0][0].numpy(), p[1][0].numpy()).levels
        np.testing.assert_allclose(levels[i], single, atol=1e-5)


def test_other_sensor_presets_build_and_run():
    torch.manual_seed(0)
    for name in ("nuscenes", "vlp16"):
        s = SENSOR_PRESETS[name]
        m = RegFormer(RegFormerConfig(sensor=s)).eval()
        src, tgt, _ = pair(s, 20000)
        with torch.no_grad():
            out = m(src, tgt)
        assert torch.isfinite(out.transform).all()
    with pytest.raises(ValueError, match="divisible"):
        RegFormerConfig(sensor=SensorConfig(height=20, width=1792))


@pytest.mark.parametrize("dtype", [torch.float16, torch.bfloat16])
def test_half_precision_with_empty_windows_stays_finite(dtype):
    """Masks must not overflow fp16 (AMP on CUDA): no NaN, close to the fp32 result."""
    torch.manual_seed(0)
    model = RegFormer(tiny_cfg()).eval()
    src, tgt, _ = pair(TINY, 4000)
    src = src[:, src[0, :, 1] > 0]  # half a scan: empty windows
    with torch.no_grad():
        ref = model(src, tgt).transform
        out = model.to(dtype)(src.to(dtype), tgt.to(dtype)).transform.float()
    assert torch.isfinite(out).all()
    assert (out - ref).abs().max() < 0.05


def test_registrar_reuses_cached_encodings_with_the_same_result():
    torch.manual_seed(3)
    model = RegFormer(tiny_cfg()).eval()
    cached = Registrar(model, "cpu", min_points=10, cache_size=4)
    plain = Registrar(model, "cpu", min_points=10, cache_size=0)
    scans = [pair(TINY, 3000, seed=s)[1][0].numpy() for s in range(4)]
    calls = []
    orig = model.encoder.forward
    model.encoder.forward = lambda *a, **k: calls.append(a[0].shape[0]) or orig(*a, **k)
    try:
        for i in range(1, 4):
            a = cached.register(scans[i], scans[i - 1]).levels
            b = plain.register(scans[i], scans[i - 1]).levels
            np.testing.assert_allclose(a, b, atol=1e-5)
    finally:
        model.encoder.forward = orig
    # scans encoded per call, cached / plain alternating: the cached registrar encodes only the
    # new scan once the previous one is known; the plain one encodes both every time
    assert calls == [2, 2, 1, 2, 1, 2]


def test_procrustes_solver_gives_unit_quaternions_and_its_correspondence_loss_is_exact():
    torch.manual_seed(0)
    model = RegFormer(tiny_cfg(pose_solver="procrustes")).eval()
    src, tgt, T = pair(TINY, 3000, yaw=0.2, t=(2.0, -0.5, 0.05))
    with torch.no_grad():
        out = model(src, tgt)
    for q, t in zip(out.quats, out.trans):
        assert torch.isfinite(q).all() and torch.isfinite(t).all()
        assert torch.allclose(q.norm(dim=-1), torch.ones(1), atol=1e-5)
    # the correspondence term is the L1 distance of the matches to the true positions:
    # zero when every match is exact, and exactly the offset when all are shifted by it
    q_gt, t_gt = gt_qt(T)
    x, _, ok = out.matches[-1]
    from regformer_ros.model.quaternion import quat_rotate
    exact = quat_rotate(q_gt, x) + t_gt.unsqueeze(1)
    lf = RegFormerLoss(corr_weight=1.0)
    _, st = lf(out.quats, out.trans, q_gt, t_gt, [(x, exact, ok)])
    assert st["corr0"] < 1e-5
    _, st = lf(out.quats, out.trans, q_gt, t_gt,
               [(x, exact + torch.tensor([0.5, -0.25, 0.0]), ok)])
    assert st["corr0"] == pytest.approx(0.75, abs=1e-4)


def test_solver_options_are_validated():
    with pytest.raises(ValueError, match="pose_solver"):
        tiny_cfg(pose_solver="svd")
    with pytest.raises(ValueError, match="corr_loss_weight"):
        tiny_cfg(corr_loss_weight=1.0)          # needs the Procrustes solver
    assert tiny_cfg(pose_solver="procrustes", corr_loss_weight=1.0).corr_loss_weight == 1.0
