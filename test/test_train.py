"""Training pipeline: pair data set and augmentation, loss going down, exact resume,
checkpoints as weight files, fp16 export, the CLI, and DDP over gloo (2 processes)."""
from __future__ import annotations

import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from regformer_ros.cli.main import main
from regformer_ros.data.dataset import DatasetError, PairDataset, collate_pairs
from regformer_ros.data.simulate import GROUND, STATIC_LABELS, SimConfig, Simulator, simulate_sequence
from regformer_ros.geometry import (invert_transform, matrix_to_quat_np, rotation_angle_deg,
                                    transform_points_np)
from regformer_ros.model.projection import project
from regformer_ros.model.regformer import RegFormer, RegFormerConfig
from regformer_ros.protocol import PAPER_AUGMENTATION, SensorConfig
from regformer_ros.registration.registrar import Registrar, read_weights
from regformer_ros.train import (TrainConfig, TrainError, export_weights, lr_factor,
                                 read_metrics, run_model, train)

REPO = Path(__file__).resolve().parents[1]
#: 16 x 256 rays: the CLI's "--sensor kitti --beams 16 --columns 256" gives the same config.
TINY = SensorConfig(height=16, width=256, fov_up_deg=2.0, fov_down_deg=-24.8)
TINY_CLI = ["--sensor", "kitti", "--beams", "16", "--columns", "256"]
SIM = {"00": SimConfig(seed=0, frames=8, sensor=TINY), "01": SimConfig(seed=1, frames=5, sensor=TINY)}


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    """Two short simulated sequences (8 and 5 scans of 16 x 256 rays)."""
    r = tmp_path_factory.mktemp("sim")
    for seq, cfg in SIM.items():
        simulate_sequence(r, seq, cfg, progress=False)
    return r


def tiny_cfg(root, out, **kw) -> TrainConfig:
    base = dict(root=str(root), out=str(out), train_seqs=["00"], val_seqs=[], gaps=[2],
                val_gaps=[2], batch_size=2, workers=0, sensor=TINY, log_every=1,
                progress=False, seed=0, threads=1)   # 1 thread: robust on a shared machine
    base.update(kw)
    return TrainConfig(**base)


# ------------------------------------------------------------------ data set and augmentation


def test_pairs_over_sequences_and_gaps(root):
    ds = PairDataset(root, ["00", "1"], gaps=[1, 2, 5], augmentation=None)
    # 8 scans: 7 + 6 + 3 pairs; 5 scans: 4 + 3 + 0 (gap 5 does not fit)
    assert len(ds) == 7 + 6 + 3 + 4 + 3
    assert ds.pairs[0] == ("00", 0, 1) and ("01", 2, 4) in ds.pairs and ("01", 0, 5) not in ds.pairs
    assert all(j - i in (1, 2, 5) for _, i, j in ds.pairs)
    sub = PairDataset(root, ["00"], gaps=[1], augmentation=None, max_pairs=3)
    assert sub.pairs == [("00", 0, 1), ("00", 3, 4), ("00", 6, 7)]
    with pytest.raises(DatasetError, match="not found"):
        PairDataset(root / "nope", ["00"])
    with pytest.raises(DatasetError, match="sequence 07"):
        PairDataset(root, ["07"])
    with pytest.raises(DatasetError, match="no pairs"):
        PairDataset(root, ["01"], gaps=[10])
    with pytest.raises(DatasetError, match="gaps"):
        PairDataset(root, ["00"], gaps=[0])


def _euler(R):
    """R = Rz(yaw) Ry(pitch) Rx(roll) -> (roll, pitch, yaw) degrees."""
    return (math.degrees(math.atan2(R[2, 1], R[2, 2])), math.degrees(-math.asin(R[2, 0])),
            math.degrees(math.atan2(R[1, 0], R[0, 0])))


def test_augmentation_keeps_ground_truth_consistent(root):
    """T_ts' maps the rotated source onto the target-frame coordinates of the same physical
    points (checked against the simulator's own world poses), within the paper's ranges."""
    sim = Simulator(SIM["00"])
    ds = PairDataset(root, ["00"], gaps=[3], augmentation=PAPER_AUGMENTATION, seed=4)
    yaws = []
    for k in range(len(ds)):
        a = ds.sample(k)
        _, i, j = a["pair"]
        R = a["R_aug"]
        roll, pitch, yaw = _euler(R)
        assert abs(roll) <= 1.0 + 1e-9 and abs(pitch) <= 1.0 + 1e-9 and abs(yaw) <= 45.0 + 1e-9
        yaws.append(yaw)
        raw = sim.scan(j)[:, :3].astype(np.float64)
        np.testing.assert_allclose(a["target"], sim.scan(i)[:, :3])
        # the same physical points, in the target frame, from the simulator's world poses
        world = transform_points_np(sim.world_poses[j], raw)
        in_target = transform_points_np(invert_transform(sim.world_poses[i]), world)
        mapped = transform_points_np(a["T"], a["source"].astype(np.float64))
        assert np.abs(mapped - in_target).max() < 1e-3
        # the source really was rotated: the un-adjusted ground truth misses by metres
        wrong = transform_points_np(a["T_raw"], a["source"].astype(np.float64))
        assert np.median(np.linalg.norm(wrong - in_target, axis=1)) > 0.5 or abs(yaw) < 2
        # and on the target scan: static structures (not the yaw-symmetric ground) of the
        # source land on the target's surfaces (16 x 256 rays: sparse, hence 0.4 m)
        _, lab = sim.scan_with_labels(j)
        static = np.isin(lab, STATIC_LABELS) & (lab != GROUND)
        d, _ = cKDTree(a["target"]).query(mapped[static])
        d_wrong, _ = cKDTree(a["target"]).query(wrong[static])
        assert static.sum() > 300 and np.median(d) < 0.4
        assert np.median(d_wrong) > 3 * np.median(d) or abs(yaw) < 5
        # item tensors: quaternion (w, x, y, z) of the adjusted rotation
        item = ds[k]
        np.testing.assert_allclose(item["q"].numpy(), matrix_to_quat_np(a["T"][:3, :3]), atol=1e-6)
        np.testing.assert_allclose(item["t"].numpy(), a["T"][:3, 3], atol=1e-5)
        assert item["source"].dtype == torch.float32 and item["source"].shape[1] == 3
    assert max(abs(y) for y in yaws) > 5          # not a no-op
    # reproducible per (epoch, index), different across epochs and indices
    np.testing.assert_array_equal(ds.rotation(2, epoch=0), ds.rotation(2, epoch=0))
    assert rotation_angle_deg(ds.rotation(2, epoch=0).T @ ds.rotation(2, epoch=1)) > 1e-3
    assert rotation_angle_deg(ds.rotation(2, epoch=0).T @ ds.rotation(3, epoch=0)) > 1e-3
    plain = PairDataset(root, ["00"], gaps=[3], augmentation=None).sample(1)
    np.testing.assert_array_equal(plain["T"], plain["T_raw"])


def test_worker_side_projection_equals_model_projection(root):
    """Images projected in the data set give the same network output as raw points."""
    pts = PairDataset(root, ["00"], gaps=[2], seed=1)
    imgs = PairDataset(root, ["00"], gaps=[2], seed=1, sensor=TINY)
    bp = collate_pairs([pts[0], pts[3]])
    bi = collate_pairs([imgs[0], imgs[3]])
    assert bp["source"].shape[0] == 2 and bp["source_valid"].dtype == torch.bool
    n0 = len(pts.sample(0)["source"])
    assert bp["source_valid"][0].sum() == n0
    assert bi["img_s"].shape == (2, 16, 256, 3) and bi["m_s"].shape == (2, 16, 256)
    img, mask = project(bp["source"], TINY, bp["source_valid"])
    torch.testing.assert_close(bi["img_s"], img)
    torch.testing.assert_close(bi["m_s"], mask)
    torch.testing.assert_close(bi["q"], bp["q"])
    torch.manual_seed(0)
    model = RegFormer(RegFormerConfig(sensor=TINY)).eval()
    with torch.no_grad():
        a, b = run_model(model, bp), run_model(model, bi)
    torch.testing.assert_close(a.transform, b.transform)


# ------------------------------------------------------------------ schedule


def test_lr_schedule_is_the_papers_step_decay():
    cfg = TrainConfig(root=".", out=".")
    assert lr_factor(0, 100, cfg) == 1.0
    assert lr_factor(1299, 100, cfg) == 1.0                 # epoch 12.99
    assert lr_factor(1300, 100, cfg) == pytest.approx(0.7)   # epoch 13
    assert lr_factor(2600, 100, cfg) == pytest.approx(0.49)
    assert lr_factor(10 ** 6, 100, cfg) == pytest.approx(cfg.lr_floor / cfg.lr)
    warm = TrainConfig(root=".", out=".", warmup_steps=10)
    assert lr_factor(0, 100, warm) == pytest.approx(0.1) and lr_factor(10, 100, warm) == 1.0


# ------------------------------------------------------------------ training


def test_a_few_steps_reduce_the_loss(root, tmp_path):
    res = train(tiny_cfg(root, tmp_path / "run", max_steps=40, batch_size=3, augment=False,
                         dropout=0.0, lr=2e-3, save_every=1000))
    assert res.step == 40 and res.stopped == "max_steps"
    err = [h["trans0"] + h["rot0"] for h in res.history]       # finest-level errors
    first, last = np.mean(err[:4]), np.mean(err[-10:])
    assert last < 0.5 * first, np.round(err, 2)
    ck = read_weights(res.last)
    # the loss's learnable k_t, k_r were optimised and saved
    assert ck["loss"]["k_t"].item() != 0.0 and ck["loss"]["k_r"].item() != -2.5
    assert ck["step"] == 40 and ck["meta"]["data"]["train"]["pairs"] == 6


def test_resume_continues_exactly(root, tmp_path):
    """Interrupted at step 2 (mid-epoch, with dropout, augmentation, a worker process and a
    validation in between) and resumed: steps 3-5 have the uninterrupted run's losses."""
    kw = dict(max_steps=5, workers=1, val_seqs=["01"], val_every=2, val_pairs=3,
              save_every=1000)
    ref = train(tiny_cfg(root, tmp_path / "ref", **kw))
    assert [h["step"] for h in ref.history] == [1, 2, 3, 4, 5]
    part = train(tiny_cfg(root, tmp_path / "run", **{**kw, "max_steps": 2}))
    assert [h["loss"] for h in part.history] == [h["loss"] for h in ref.history[:2]]
    with pytest.raises(TrainError, match="already holds a run"):
        train(tiny_cfg(root, tmp_path / "run", **kw))
    rest = train(tiny_cfg(root, tmp_path / "run", resume="auto", **kw))
    assert [h["step"] for h in rest.history] == [3, 4, 5]
    np.testing.assert_allclose([h["loss"] for h in rest.history],
                               [h["loss"] for h in ref.history[2:]], rtol=1e-6, atol=0)
    assert rest.epoch == ref.epoch == 1 and rest.step == 5
    # the metrics log has each step once, in order, and validations at steps 2, 4, 5
    m = read_metrics(tmp_path / "run" / "metrics.csv")
    assert list(m["train"]["step"]) == [1, 2, 3, 4, 5]
    assert list(m["val"]["step"]) == [2, 4, 5]
    assert (tmp_path / "run" / "curves.png").stat().st_size > 1000
    assert (tmp_path / "run" / "best.pt").is_file()
    # a checkpoint is a weight file: the registrar loads it
    for name in ("last.pt", "best.pt"):
        reg = Registrar.load(tmp_path / "run" / name)
        assert reg.trained and reg.sensor == TINY
    ck = read_weights(tmp_path / "run" / "last.pt")
    state = Registrar.load(tmp_path / "run" / "last.pt").model.state_dict()
    assert all(torch.equal(state[k], v) for k, v in ck["model"].items())
    assert ck["step"] == 5 and ck["epoch"] == 1 and ck["epoch_step"] == 2


def test_export_is_small_and_loads_as_fp32(root, tmp_path):
    res = train(tiny_cfg(root, tmp_path / "run", max_steps=1))
    ck = tmp_path / "run" / "last.pt"
    small = export_weights(ck, tmp_path / "w16.pt", "fp16")
    full = export_weights(ck, tmp_path / "w32.pt", "fp32")
    assert small.stat().st_size < 0.6 * full.stat().st_size < 0.6 * ck.stat().st_size
    blob = read_weights(small)
    assert blob["model"]["head.fc_q.weight"].dtype == torch.float16
    meta = blob["meta"]
    assert meta["steps"] == res.step == 1 and meta["storage_dtype"] == "fp16"
    assert meta["data"]["train"]["seqs"] == ["00"] and meta["wall_time_s"] > 0
    a, b = Registrar.load(small), Registrar.load(full)
    assert all(p.dtype == torch.float32 for p in a.model.parameters())
    # buffers are not rounded (masks hold -1e9 and must not overflow to -inf)
    for (k, x), (_, y) in zip(a.model.state_dict().items(), b.model.state_dict().items()):
        if not x.is_floating_point() or k.endswith(("region_mask",)):
            assert torch.equal(x, y), k
    src = Simulator(SIM["00"]).scan(2)
    tgt = Simulator(SIM["00"]).scan(0)
    Ta = a.register(src, tgt).transform
    Tb = b.register(src, tgt).transform
    assert np.isfinite(Ta).all() and np.abs(Ta - Tb).max() < 2e-2


def test_time_limit_stops_and_saves_and_init_loads_weights(root, tmp_path):
    res = train(tiny_cfg(root, tmp_path / "a", max_steps=50, time_limit_s=1e-3))
    assert res.stopped == "time_limit" and res.step == 1
    assert read_weights(res.last)["step"] == 1
    # --init: a fresh run (step 0, new optimiser) from those weights; a vanishing lr keeps them
    res2 = train(tiny_cfg(root, tmp_path / "b", max_steps=1, init=str(res.last), lr=1e-12,
                          warmup_steps=0))
    assert res2.step == 1
    w0, w1 = read_weights(res.last)["model"], read_weights(res2.last)["model"]
    assert all(torch.allclose(w0[k], w1[k], atol=1e-8) for k in w0)
    with pytest.raises(TrainError, match="not found"):
        train(tiny_cfg(root, tmp_path / "c", init=str(tmp_path / "none.pt")))
    # an exported weight file carries the loss weighting (k_t, k_r) into --init too: the
    # fine-tuning starts from the trained balance, not from k_t = 0, k_r = -2.5
    from regformer_ros.train import export_weights
    from regformer_ros.train.model import build
    exported = export_weights(res.last, tmp_path / "w.pt")
    want = read_weights(res.last)["loss"]
    assert read_weights(exported)["meta"]["k_t"] == pytest.approx(float(want["k_t"]))
    moved = export_weights(res.last, tmp_path / "w2.pt", extra_meta={"k_t": 0.7, "k_r": -3.3})
    _, loss = build(tiny_cfg(root, tmp_path / "d", init=str(moved)), None)
    assert float(loss.k_t.detach()) == pytest.approx(0.7)
    assert float(loss.k_r.detach()) == pytest.approx(-3.3)


def test_l2sp_pulls_toward_init_weights_also_after_resume(root, tmp_path):
    """--l2sp: the penalty is logged, needs --init, keeps the weights nearer --init than
    plain fine-tuning from the same start, and anchors on --init (not on the resumed
    checkpoint) after --resume."""
    start = train(tiny_cfg(root, tmp_path / "s", max_steps=1)).last
    w0 = read_weights(start)["model"]

    def dist(path):
        w = read_weights(path)["model"]
        return sum(float(((w[k].float() - w0[k].float()) ** 2).sum()) for k in w0
                   if w0[k].is_floating_point())

    kw = dict(max_steps=6, init=str(start), lr=1e-3, warmup_steps=0)
    plain = train(tiny_cfg(root, tmp_path / "p", **kw))
    held = train(tiny_cfg(root, tmp_path / "h", l2sp=1e4, **kw))
    assert "l2sp" in held.history[-1] and "l2sp" not in plain.history[-1]
    assert held.history[0]["l2sp"] == pytest.approx(0.0, abs=1e-12)   # starts at the anchor
    assert dist(held.last) < 0.5 * dist(plain.last)
    # resumed: the penalty still measures the distance to --init (grows from 0, not reset)
    more = train(tiny_cfg(root, tmp_path / "h", l2sp=1e4, resume="auto",
                          **{**kw, "max_steps": 8}))
    assert more.history[0]["l2sp"] > 0
    with pytest.raises(TrainError, match="--l2sp needs --init"):
        train(tiny_cfg(root, tmp_path / "x", l2sp=1.0))


def test_distill_keeps_outputs_near_init_on_labelled_pairs(root, tmp_path):
    """--distill: the loss against a frozen --init is logged, starts at 0 (student = teacher,
    no dropout), keeps the network's outputs on the training pairs nearer --init's than plain
    fine-tuning from the same start, and needs --init."""
    from regformer_ros.train.model import run_model
    from regformer_ros.registration.registrar import build_model

    start = train(tiny_cfg(root, tmp_path / "s", max_steps=1, dropout=0.0)).last
    batch = collate_pairs([PairDataset(root, ["00"], gaps=[2], sensor=TINY)[i]
                           for i in range(4)])

    def gap(path):
        a = build_model(read_weights(path), source="test").eval()
        b = build_model(read_weights(start), source="test").eval()
        with torch.no_grad():
            oa, ob = run_model(a, batch), run_model(b, batch)
        return float(sum((x - y).abs().sum() for x, y in zip(oa.trans, ob.trans)))

    kw = dict(max_steps=6, init=str(start), lr=1e-3, warmup_steps=0, dropout=0.0)
    plain = train(tiny_cfg(root, tmp_path / "p", **kw))
    held = train(tiny_cfg(root, tmp_path / "h", distill=100.0, **kw))
    assert "distill" in held.history[-1] and "distill" not in plain.history[-1]
    assert held.history[0]["distill"] == pytest.approx(0.0, abs=1e-5)
    assert held.history[0]["distill_pairs"] == 2          # the whole batch has poses
    assert held.history[-1]["distill"] > 0
    assert gap(held.last) < 0.5 * gap(plain.last)
    with pytest.raises(TrainError, match="--distill needs --init"):
        train(tiny_cfg(root, tmp_path / "x", distill=1.0))


def test_mixed_precision_step_on_cpu_autocast(root):
    """The AMP code path (autocast around the network, fp32 loss) on CPU bf16 autocast."""
    from regformer_ros.model.loss import RegFormerLoss
    from regformer_ros.train.model import TrainStep

    ds = PairDataset(root, ["00"], gaps=[2], sensor=TINY)
    batch = collate_pairs([ds[0], ds[1]])
    torch.manual_seed(0)
    model = RegFormer(RegFormerConfig(sensor=TINY, dropout=0.0))
    ref, _, _ = TrainStep(model, RegFormerLoss())(batch)
    step = TrainStep(model, RegFormerLoss(), lambda: torch.autocast("cpu", dtype=torch.bfloat16))
    loss, _, out = step(batch)
    loss.backward()
    assert out.quats[-1].dtype == torch.float32
    assert all(p.grad is not None and torch.isfinite(p.grad).all() for p in model.parameters())
    assert float(loss.detach()) == pytest.approx(float(ref.detach()), rel=0.05)


# ------------------------------------------------------------------ CLI


def test_cli_help_and_one_line_errors(root, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["train", "--help"])
    assert exc.value.code == 0
    text = capsys.readouterr().out
    for flag in ("--resume", "--gaps", "--amp", "--export", "--val-every", "--lr-step-epochs"):
        assert flag in text
    cases = [
        (["--root", str(tmp_path / "missing"), "--out", str(tmp_path / "o")], "not found"),
        (["--root", str(root), "--train-seqs", "42", "--out", str(tmp_path / "o")], "sequence 42"),
        (["--root", str(root), "--train-seqs", "01", "--gaps", "10", "--out",
          str(tmp_path / "o")], "no pairs"),
        (["--root", str(root), "--out", str(tmp_path / "o"), "--time-limit", "soon"],
         "time-limit"),
        (["--out", str(tmp_path / "o")], "--root is required"),
        (["--root", str(root), "--out", str(tmp_path / "o"), "--aug-yaw", "-3"], "--aug-yaw"),
        (["--root", str(root), "--train-seqs", "00", "--val-seqs", "--out", str(tmp_path / "o"),
          "--resume", str(tmp_path / "none.pt")], "checkpoint not found"),
        (["--root", str(root), "--train-seqs", "00", "--val-seqs", "--out", str(tmp_path / "o"),
          "--amp"] + TINY_CLI, "CUDA"),
        (["--export", str(tmp_path / "none.pt"), str(tmp_path / "w.pt")], "not found"),
    ]
    for args, msg in cases:
        assert main(["train"] + args) == 2, args
        err = capsys.readouterr().err.strip()
        assert msg in err and len(err.splitlines()) == 1, err


def test_cli_trains_and_exports(root, tmp_path, capsys):
    out = tmp_path / "run"
    args = ["train", "--root", str(root), "--train-seqs", "00", "--val-seqs", "01",
            "--gaps", "1", "2", "--val-gaps", "2", "--batch-size", "4", "--max-steps", "2",
            "--workers", "0", "--threads", "1", "--quiet", "--aug-yaw", "10", "--aug-tilt", "0.5",
            "--out", str(out)] + TINY_CLI
    assert main(args) == 0
    assert "stopped (max_steps) at step 2" in capsys.readouterr().out
    ck = read_weights(out / "last.pt")
    assert ck["train_config"]["gaps"] == [1, 2] and ck["meta"]["data"]["train"]["pairs"] == 13
    assert ck["meta"]["data"]["train"]["augmentation"] == {"yaw_deg": 10.0, "pitch_deg": 0.5,
                                                           "roll_deg": 0.5}
    assert main(["train", "--export", str(out / "best.pt"), str(tmp_path / "w.pt")]) == 0
    assert Registrar.load(tmp_path / "w.pt").trained


def test_ddp_two_processes_on_cpu(root, tmp_path):
    """torchrun, 2 processes x batch 1, gloo, with a sharded validation: the same losses,
    weights and validation as one process with batch 2 (DistributedSampler gives rank r the
    samples r::2 of the permutation a batch of 2 takes in order); only rank 0 writes."""
    out = tmp_path / "ddp"
    common = ["--root", str(root), "--train-seqs", "00", "--val-seqs", "01", "--val-gaps", "2",
              "--val-pairs", "3", "--gaps", "2", "--max-steps", "3", "--dropout", "0",
              "--log-every", "1", "--workers", "0", "--threads", "1", "--quiet"] + TINY_CLI
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "regformer_ros.cli.main", "train", "--batch-size", "1", "--out", str(out)] + common
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONPATH=str(REPO))
    proc = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=240)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    assert proc.stdout.count("stopped (max_steps)") == 1      # only rank 0 reports
    ck = read_weights(out / "last.pt")
    assert ck["step"] == 3 and ck["meta"]["world_size"] == 2 and len(ck["rng"]) == 2
    assert ck["meta"]["val"]["pairs"] == 3                     # both shards gathered
    assert not list(out.glob(".*tmp*"))

    single = tmp_path / "single"
    assert main(["train", "--batch-size", "2", "--out", str(single)] + common) == 0
    a, b = read_metrics(out / "metrics.csv"), read_metrics(single / "metrics.csv")
    np.testing.assert_allclose(a["train"]["loss"], b["train"]["loss"], rtol=1e-4)
    np.testing.assert_allclose(a["val"]["val_rte3"], b["val"]["val_rte3"], rtol=1e-3)
    w1, w2 = ck["model"], read_weights(single / "last.pt")["model"]
    diff = max(float((w1[k].float() - w2[k].float()).abs().max()) for k in w1)
    assert diff < 1e-3, diff


# ------------------------------------------------------------------ self-supervised adaptation


@pytest.fixture(scope="module")
def unlabelled(tmp_path_factory):
    """A 7-scan full-resolution town whose poses are withheld, and its true poses."""
    r = tmp_path_factory.mktemp("unlabelled")
    simulate_sequence(r, "00", SimConfig(seed=5801, frames=7, scene="suburb"), progress=False)
    from regformer_ros.data.kitti import KittiSequence

    truth = KittiSequence(r, "00").poses_lidar
    (r / "poses" / "00.txt").unlink()
    return r, truth


def test_pseudo_labels_follow_the_truth_and_leave_rejected_steps_out(unlabelled, tmp_path):
    from regformer_ros.data.kitti import KittiSequence
    from regformer_ros.data.pseudo import PseudoLabels, pseudo_label_sequence
    from regformer_ros.registration.pipeline import RegistrationPipeline

    r, truth = unlabelled
    seq = KittiSequence(r, "00")
    assert not seq.has_ground_truth
    with pytest.raises(DatasetError, match="pseudo-labels"):
        PairDataset(r, ["00"], gaps=[1], augmentation=None)
    reg = Registrar.load("default", backend="eager")
    with pytest.raises(ValueError, match="GICP"):
        pseudo_label_sequence(seq, RegistrationPipeline(reg, refine="none"), progress=False)
    lab = pseudo_label_sequence(seq, RegistrationPipeline(reg, refine="gicp"), progress=False)
    assert len(lab) == 7 and lab.accepted == 6 and not lab.step_ok[0]
    for i, j in ((0, 1), (0, 6), (2, 5)):
        T_true = invert_transform(truth[i]) @ truth[j]
        err = np.linalg.norm(lab.pair_gt(i, j)[:3, 3] - T_true[:3, 3])
        assert err < 0.02, (i, j, err)                     # the teacher is centimetre-true
    lab.save(tmp_path / "00.npz")
    back = PseudoLabels.load(tmp_path / "00.npz")
    np.testing.assert_array_equal(back.poses_lidar, lab.poses_lidar)
    back.step_ok[3] = False                                 # as if verification rejected 2 -> 3
    ds = PairDataset(r, ["00"], gaps=[1, 2], augmentation=None, labels={"0": back})
    assert ("00", 3, 4) in ds.pairs and ("00", 0, 2) in ds.pairs
    assert not [p for p in ds.pairs if p[1] < 3 <= p[2]]    # no pair across the rejected step
    np.testing.assert_allclose(ds.sample(0)["T"], back.pair_gt(*ds.pairs[0][1:]))


def test_cli_trains_on_pseudo_labels(unlabelled, tmp_path):
    r, _ = unlabelled
    out = tmp_path / "run"
    assert main(["train", "--root", str(r), "--train-seqs", "00", "--val-seqs", "--gaps", "2",
                 "--pseudo-labels", "--max-steps", "2", "--batch-size", "2", "--workers", "0",
                 "--threads", "1", "--out", str(out), "--quiet", *TINY_CLI]) == 0
    assert (out / "pseudo_labels" / "00.npz").is_file() and (out / "last.pt").is_file()
    # --distill matches the teacher on labelled pairs only: none here (all pseudo-labelled)
    more = tmp_path / "distilled"
    assert main(["train", "--root", str(r), "--train-seqs", "00", "--val-seqs", "--gaps", "2",
                 "--pseudo-labels", "--max-steps", "2", "--batch-size", "2", "--workers", "0",
                 "--threads", "1", "--out", str(more), "--quiet", "--init", str(out / "last.pt"),
                 "--distill", "1", *TINY_CLI]) == 0
    rows = read_metrics(more / "metrics.csv")["train"]
    assert rows["distill_pairs"].size and not rows["distill_pairs"].any() and not rows["distill"].any()


# ------------------------------------------------------------------ several sensors in one root


def test_each_sequence_projected_over_its_own_sensor(root):
    wide = SensorConfig(height=16, width=256, fov_up_deg=15.0, fov_down_deg=-15.0)
    ds = PairDataset(root, ["00", "01"], gaps=[1], augmentation=None,
                     sensor={"0": TINY, "01": wide})
    for k, (seq, i, j) in enumerate(ds.pairs):
        if seq in ("00", "01") and (k == 0 or ds.pairs[k - 1][0] != seq):
            item, a = ds[k], ds.sample(k)
            own = TINY if seq == "00" else wide
            other = wide if seq == "00" else TINY
            img, _ = project(torch.from_numpy(a["source"])[None], own)
            torch.testing.assert_close(item["img_s"], img[0])
            assert not torch.equal(item["img_s"], project(torch.from_numpy(a["source"])[None],
                                                          other)[0][0])
    with pytest.raises(DatasetError, match="no sensor geometry for sequence"):
        PairDataset(root, ["00", "01"], gaps=[1], sensor={"00": TINY})
    with pytest.raises(DatasetError, match="share one image size"):
        PairDataset(root, ["00", "01"], gaps=[1],
                    sensor={"00": TINY, "01": SensorConfig(height=32, width=256)})


def test_cli_detects_a_sensor_per_sequence(tmp_path, capsys):
    """A root that mixes a VLP-16 and a KITTI HDL-64E drive: --sensor auto finds both, and
    each sequence is projected over its own FOV into the one network image."""
    from regformer_ros.protocol import sensor_preset

    r = tmp_path / "mixed"
    simulate_sequence(r, "00", SimConfig(seed=3, frames=3, sensor=sensor_preset("vlp16", width=512)),
                      progress=False)
    simulate_sequence(r, "01", SimConfig(seed=4, frames=3, sensor=sensor_preset("kitti", width=512)),
                      progress=False)
    assert main(["train", "--root", str(r), "--train-seqs", "00", "01", "--val-seqs",
                 "--out", str(tmp_path / "run"), "--sensor", "auto", "--gaps", "1",
                 "--max-steps", "1", "--batch-size", "1", "--workers", "0", "--quiet"]) == 0
    err = capsys.readouterr().err
    assert "Velodyne VLP-16" in err and "HDL-64E" in err and "sensors differ" in err, err
    ck = read_weights(tmp_path / "run" / "last.pt")
    per = ck["train_config"]["seq_sensors"]
    assert (per["00"]["fov_up_deg"], per["00"]["fov_down_deg"]) == (15.0, -15.0)
    assert per["01"]["fov_up_deg"] < 5 and per["01"]["fov_down_deg"] < -20
