"""benchmarks/interpolate_weights.py: WiSE-FT averaging of two weight files of one network."""
import importlib.util
from dataclasses import replace
from pathlib import Path

import pytest
import torch

from regformer_ros.model.regformer import RegFormer, RegFormerConfig
from regformer_ros.protocol import sensor_preset
from regformer_ros.registration.registrar import WeightsError, read_weights, save_weights

ROOT = Path(__file__).resolve().parents[1]


def _module():
    spec = importlib.util.spec_from_file_location("interpolate_weights",
                                                  ROOT / "benchmarks" / "interpolate_weights.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def _weights(path, seed, fov_up=None):
    sensor = sensor_preset("vlp16", width=256)
    if fov_up is not None:
        sensor = replace(sensor, fov_up_deg=fov_up)
    torch.manual_seed(seed)
    save_weights(path, RegFormer(RegFormerConfig(sensor=sensor)))
    return read_weights(path)


def test_interpolation_is_the_weighted_mean_and_keeps_a_s_sensor(tmp_path):
    m = _module()
    a = _weights(tmp_path / "a.pt", 0)
    b = _weights(tmp_path / "b.pt", 1, fov_up=5.0)      # another FOV, the same network
    out = m.interpolate(a, b, 0.3)
    assert out["config"] == a["config"]
    floats = [k for k, v in a["model"].items() if v.is_floating_point()]
    assert floats and any(not torch.equal(a["model"][k], b["model"][k]) for k in floats)
    for k in floats:
        want = 0.7 * a["model"][k].float() + 0.3 * b["model"][k].float()
        assert torch.allclose(out["model"][k], want, atol=1e-6), k
    assert all(torch.equal(m.interpolate(a, b, 0.0)["model"][k], a["model"][k].float())
               for k in floats)
    # a weight file the registrar loads
    torch.save(out, tmp_path / "w.pt")
    assert read_weights(tmp_path / "w.pt")["config"] == a["config"]


def test_different_networks_are_refused(tmp_path):
    m = _module()
    a = _weights(tmp_path / "a.pt", 0)
    torch.manual_seed(0)
    save_weights(tmp_path / "c.pt", RegFormer(RegFormerConfig(
        sensor=sensor_preset("vlp16", width=256), dims=(8, 16, 32, 64))))
    with pytest.raises(WeightsError, match="different networks|differ"):
        m.interpolate(a, read_weights(tmp_path / "c.pt"), 0.5)
