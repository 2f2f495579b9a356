"""The shipped default weights: small, loaded by default, sane outputs, usable by eval / run."""
import json

import numpy as np
import pytest
import torch
from conftest import simulate_root

from regformer_ros.cli.main import main
from regformer_ros.data.kitti import KittiSequence
from regformer_ros.registration.registrar import DEFAULT_WEIGHTS, Registrar, read_weights

FRAMES = 8


@pytest.fixture(scope="module")
def sim_root(tmp_path_factory):
    # seed 5151: neither a training (1000-1017, 2000-2001) nor a held-out test seed (3000-3002)
    return simulate_root(tmp_path_factory, "sim_w", "00", FRAMES, 5151)


def test_shipped_file_is_small_and_carries_its_config():
    assert DEFAULT_WEIGHTS.is_file(), f"shipped weights missing: {DEFAULT_WEIGHTS}"
    assert DEFAULT_WEIGHTS.stat().st_size < 8 * 2 ** 20
    blob = read_weights(DEFAULT_WEIGHTS)
    meta = blob["meta"]
    assert meta.get("trained", True) is True and meta["steps"] >= 1000
    assert blob["config"]["pose_solver"] == "procrustes"
    assert blob["config"]["sensor"]["width"] == 1792 and blob["config"]["sensor"]["height"] == 64


def test_default_load_is_trained_and_outputs_unit_quaternions(sim_root):
    reg = Registrar.load("default")
    assert reg.trained and reg.weights_path == DEFAULT_WEIGHTS
    seq = KittiSequence(sim_root, "00")
    res = reg.register(seq.scan(0), seq.scan(1))
    T = np.asarray(res.transform)
    assert T.shape == (4, 4) and np.isfinite(T).all()
    np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-4)
    for Tl in res.levels:
        assert np.isfinite(np.asarray(Tl)).all()
    # the raw network: unit quaternions at every level
    src = torch.from_numpy(seq.scan(0)[:, :3].astype(np.float32))[None]
    tgt = torch.from_numpy(seq.scan(1)[:, :3].astype(np.float32))[None]
    with torch.no_grad():
        out = reg.model(src, tgt)
    for q in out.quats:
        assert torch.allclose(q.norm(dim=-1), torch.ones(1), atol=1e-4)


def test_eval_runs_with_the_shipped_weights(sim_root, tmp_path, capsys):
    out = tmp_path / "ev"
    rc = main(["eval", "--kitti", str(sim_root), "--seqs", "00", "--gap", "1", "--out", str(out),
               "--no-progress"])
    assert rc == 0
    captured = capsys.readouterr()
    assert "overall" in captured.out and "RR %" in captured.out
    assert "UNTRAINED" not in captured.out + captured.err
    res = json.loads((out / "eval.json").read_text())
    assert res["overall"]["levels"]["0"]["pairs"] == FRAMES - 1
    # an accuracy bound, not just finite numbers: the network alone at gap 1 on a street it
    # never saw (an untrained network is about 1 m off; the shipped one about 0.1-0.2 m)
    lvl0 = res["overall"]["levels"]["0"]
    assert lvl0["rr"] == 1.0 and lvl0["rte_mean"] < 0.35 and lvl0["rre_mean"] < 0.6, lvl0
