"""``regformer interpolate`` (registrar.interpolate_weights): WiSE-FT averaging of two weight
files of one network."""
from dataclasses import replace

import pytest
import torch

from regformer_ros.cli.main import main
from regformer_ros.model.regformer import RegFormer, RegFormerConfig
from regformer_ros.protocol import sensor_preset
from regformer_ros.registration.registrar import (WeightsError, interpolate_weights,
                                                  read_weights, save_weights)


def _weights(path, seed, fov_up=None):
    sensor = sensor_preset("vlp16", width=256)
    if fov_up is not None:
        sensor = replace(sensor, fov_up_deg=fov_up)
    torch.manual_seed(seed)
    save_weights(path, RegFormer(RegFormerConfig(sensor=sensor)))
    return read_weights(path)


def test_interpolation_is_the_weighted_mean_and_keeps_a_s_sensor(tmp_path):
    a = _weights(tmp_path / "a.pt", 0)
    b = _weights(tmp_path / "b.pt", 1, fov_up=5.0)      # another FOV, the same network
    out = interpolate_weights(a, b, 0.3)
    assert out["config"] == a["config"]
    floats = [k for k, v in a["model"].items() if v.is_floating_point()]
    assert floats and any(not torch.equal(a["model"][k], b["model"][k]) for k in floats)
    for k in floats:
        want = 0.7 * a["model"][k].float() + 0.3 * b["model"][k].float()
        assert torch.allclose(out["model"][k], want, atol=1e-6), k
    assert all(torch.equal(interpolate_weights(a, b, 0.0)["model"][k], a["model"][k].float())
               for k in floats)
    # the command writes a weight file the registrar loads, the same average
    assert main(["interpolate", str(tmp_path / "a.pt"), str(tmp_path / "b.pt"), "--alpha",
                 "0.3", "--out", str(tmp_path / "w.pt")]) == 0
    w = read_weights(tmp_path / "w.pt")
    assert w["config"] == a["config"]
    assert all(torch.allclose(w["model"][k], out["model"][k]) for k in floats)


def test_different_networks_and_bad_alphas_are_refused(tmp_path, capsys):
    a = _weights(tmp_path / "a.pt", 0)
    torch.manual_seed(0)
    save_weights(tmp_path / "c.pt", RegFormer(RegFormerConfig(
        sensor=sensor_preset("vlp16", width=256), dims=(8, 16, 32, 64))))
    with pytest.raises(WeightsError, match="different networks|differ"):
        interpolate_weights(a, read_weights(tmp_path / "c.pt"), 0.5)
    with pytest.raises(WeightsError, match="alpha must be in"):
        interpolate_weights(a, a, 1.5)
    assert main(["interpolate", str(tmp_path / "a.pt"), str(tmp_path / "c.pt"), "--alpha",
                 "0.5", "--out", str(tmp_path / "x.pt")]) == 2
    assert "different networks" in capsys.readouterr().err
    assert not (tmp_path / "x.pt").exists()
