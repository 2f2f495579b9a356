"""Domain randomisation of the simulator: the layout and the per-seed sensor and drive draws.

``draw_style`` resolves ``SimConfig.scene`` to a layout (``sim_scene.SceneStyle``; "random"
draws one of ``SCENES`` per seed) and, with ``SimConfig.randomize``, draws the settings that
replace the config's own: range noise, dropouts, per-beam dropouts, the beam table (64-beam
sensors: the HDL-64E table or a spacing in [0.5, 0.8]), mount height and tilt, terrain
amplitude, intensity falloff and weak-return loss, acceleration, braking, lateral
acceleration, stops, traffic and cruising speed. All of it comes from one stream of its own
(``[seed, 20]``), so a "street" config without randomisation is exactly the original simulator.

Part of ``data/simulate.py`` (which re-exports the public names).
"""
from __future__ import annotations

from typing import Tuple

import numpy as np

from ..protocol import HDL64E_ELEVATIONS_DEG
from .sim_config import SCENES, SimConfig, beam_elevations
from .sim_scene import LAYOUTS, SceneStyle



def draw_style(cfg: SimConfig) -> Tuple[SceneStyle, dict]:
    """The layout of ``cfg.scene`` and, with ``cfg.randomize``, the drawn config overrides.

    Draws come from a stream of their own ([seed, 20]), so a "street" config without
    randomisation is exactly the original simulator.
    """
    if cfg.scene == "street" and not cfg.randomize:
        return SceneStyle(), {}
    rng = np.random.default_rng([int(cfg.seed), 20])
    layout = SCENES[int(rng.integers(len(SCENES)))] if cfg.scene == "random" else cfg.scene
    style = SceneStyle(layout=layout, **LAYOUTS.get(layout, {}))
    if not cfg.randomize:
        return style, {}
    u = rng.uniform
    over = dict(
        noise_std=u(0.01, 0.035), dropout=u(0.02, 0.12),
        beam_dropout=u(0.0, 0.03) if rng.random() < 0.5 else 0.0,
        mount_height=u(1.5, 2.1),
        mount_roll_deg=float(np.clip(rng.normal(0.0, 1.0), -2.5, 2.5)),
        mount_pitch_deg=float(np.clip(rng.normal(0.0, 1.0), -2.5, 2.5)),
        terrain_amplitude=u(0.0, 2.5), intensity_range_m=u(30.0, 120.0),
        min_intensity=u(0.0, 0.08), max_accel=u(1.5, 3.5), max_decel=u(2.0, 6.0),
        max_lateral_accel=u(2.0, 4.0), stop_prob=u(0.02, 0.12),
        moving_cars_per_km=u(0.0, 25.0))
    if layout == "open":
        over.update(speed_typical=u(10.0, 17.0), speed_max=max(cfg.speed_max, 20.0))
    else:
        over.update(speed_typical=u(5.0, 12.0))
    hdl = rng.random() < 0.5
    spacing = u(0.5, 0.8)
    if cfg.beam_profile is None and cfg.sensor.height == len(HDL64E_ELEVATIONS_DEG):
        over["beam_profile"] = "hdl64e" if hdl else spacing
        try:
            beam_elevations(cfg.sensor, "hdl64e")
        except ValueError:                      # the table does not fit this FOV
            over["beam_profile"] = spacing
    return style, over
