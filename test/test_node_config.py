"""The node's typed configuration, without ROS: defaults, conversions and one-line errors."""
from __future__ import annotations

import math

import numpy as np
import pytest

from regformer_ros.ros.node_config import PARAMETERS, ConfigError, NodeConfig


def _values(**kw):
    v = {name: default for name, (default, _meaning) in PARAMETERS.items()}
    v.update(kw)
    return v


def test_defaults_give_a_typed_config():
    c = NodeConfig.from_parameters(_values())
    assert c.gap == 1 and c.refine == "gicp" and c.odom_frame == "odom" and c.deskew is True
    np.testing.assert_array_equal(c.extrinsic, np.eye(4))
    assert c.refine_config.threads == PARAMETERS["refine_threads"][0]
    with pytest.raises(Exception):
        c.gap = 3                                        # frozen: one place builds it


def test_conversions():
    c = NodeConfig.from_parameters(_values(extrinsic_translation=[1.0, 0.0, 2.0],
                                           extrinsic_rotation=[0.0, 0.0, math.pi / 2],
                                           refine="NONE", qos_reliability="Best-Effort",
                                           weights="  "))
    np.testing.assert_allclose(c.extrinsic[:3, 3], [1.0, 0.0, 2.0])
    np.testing.assert_allclose(c.extrinsic[:3, :3] @ [1.0, 0.0, 0.0], [0.0, 1.0, 0.0],
                               atol=1e-12)
    assert c.refine == "none" and c.qos_reliability == "best_effort" and c.weights == "default"


@pytest.mark.parametrize("name,value,words", [
    ("gap", 0, "gap must be an integer >= 1"),
    ("gap", True, "gap must be an integer"),
    ("refine", "icp", "refine must be one of"),
    ("extrinsic_rotation", [0.0, 1.0], "needs 3 or 4 values"),
    ("pose_covariance_diagonal", [1.0] * 5, "needs 6 values"),
    ("odom_frame", "", "odom_frame must not be empty"),
    ("deskew_passes", 3, "deskew_passes must be 1 or 2"),
    ("min_structure_inliers", -1.0, "min_structure_inliers"),
])
def test_bad_values_name_the_parameter(name, value, words):
    with pytest.raises(ConfigError, match=words):
        NodeConfig.from_parameters(_values(**{name: value}))


def test_missing_parameters_are_named():
    v = _values()
    del v["gap"]
    with pytest.raises(ConfigError, match="missing: gap"):
        NodeConfig.from_parameters(v)


def test_the_readme_parameter_table_is_the_parameter_list_with_live_marks():
    import importlib.util
    from pathlib import Path

    from regformer_ros.ros.node_config import LIVE_PARAMETERS

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("write_node_config",
                                                  root / "scripts" / "write_node_config.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    readme = (root / "README.md").read_text()
    assert mod.update_readme(readme) == readme, "run scripts/write_node_config.py"
    assert set(LIVE_PARAMETERS) <= set(PARAMETERS)
    live_rows = [line for line in readme.splitlines() if line.startswith("| `")
                 and "| live |" in line]
    assert len(live_rows) == len(LIVE_PARAMETERS)


def test_sensor_options_are_checked_at_start():
    c = NodeConfig.from_parameters(_values(sensor="os1-128", sensor_fov=[20.0, -20.0]))
    assert c.sensor_geometry.height == 128 and c.sensor_geometry.fov_up_deg == 20.0
    assert NodeConfig.from_parameters(_values()).sensor_geometry is None      # auto
    with pytest.raises(ConfigError, match="unknown sensor 'os3'"):
        NodeConfig.from_parameters(_values(sensor="os3"))


def test_heading_parameter():
    assert NodeConfig.from_parameters(_values()).heading == "auto"
    assert NodeConfig.from_parameters(_values(heading="124")).heading == 124.0
    assert NodeConfig.from_parameters(_values(heading=" Off")).heading == "off"
    with pytest.raises(ConfigError, match="^parameter heading must be auto, off or an angle"):
        NodeConfig.from_parameters(_values(heading="sideways"))
    # what `-p heading:=124` and `-p heading:=off` arrive as (an integer, YAML's false)
    assert NodeConfig.from_parameters(_values(heading=124)).heading == 124.0
    assert NodeConfig.from_parameters(_values(heading=-30.5)).heading == -30.5
    assert NodeConfig.from_parameters(_values(heading=False)).heading == "off"
    with pytest.raises(ConfigError, match="^parameter heading must be auto, off or an angle"):
        NodeConfig.from_parameters(_values(heading=True))


def test_network_parameter():
    assert NodeConfig.from_parameters(_values()).network == "realtime"
    assert NodeConfig.from_parameters(_values(network="Every_Pair")).network == "every_pair"
    # `-p network:=off` arrives as YAML 1.1's false
    assert NodeConfig.from_parameters(_values(network=False)).network == "off"
    with pytest.raises(ConfigError, match="^parameter network must be one of realtime, "
                                          "every_pair, off, got 'always'"):
        NodeConfig.from_parameters(_values(network="always"))
    with pytest.raises(ConfigError, match="^parameter network_nice must be an integer in 0-19"):
        NodeConfig.from_parameters(_values(network_nice=20))


def test_robot_localization_recipe_takes_the_verified_twist():
    """config/robot_localization_ekf.yaml (the README's recipe): ekf_node fuses the node's
    odometry topic (verified scans only, not the predictions' topic) by its six velocities,
    nothing absolute, and names the node's default frames."""
    from pathlib import Path

    import yaml

    from regformer_ros.ros.node import TOPIC_ODOMETRY, TOPIC_PREDICTED

    repo = Path(__file__).resolve().parents[1]
    cfg = yaml.safe_load((repo / "config" / "robot_localization_ekf.yaml").read_text())
    p = cfg["ekf_filter_node"]["ros__parameters"]
    assert p["odom0"] == TOPIC_ODOMETRY and TOPIC_PREDICTED not in str(cfg)
    flags = p["odom0_config"]
    assert len(flags) == 15 and flags[6:12] == [True] * 6
    assert not any(flags[:6]) and not any(flags[12:])
    assert p["odom_frame"] == PARAMETERS["odom_frame"][0]
    assert p["base_link_frame"] == PARAMETERS["base_frame"][0]
