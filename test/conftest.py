"""Shared pytest fixtures."""
import os

import pytest


@pytest.fixture(scope="session")
def ros_domain_id():
    """A ROS_DOMAIN_ID unique to this test run (from the pid), set for rclpy and subprocesses.

    Also pins RMW_IMPLEMENTATION=rmw_fastrtps_cpp and keeps discovery on this machine, so
    parallel test runs do not see each other. Returns the domain id (int); the previous
    environment is restored afterwards.
    """
    domain = 1 + os.getpid() % 100  # 1..100: ports of domains 0..101 never collide
    wanted = {"ROS_DOMAIN_ID": str(domain), "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
              "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST"}
    saved = {k: os.environ.get(k) for k in wanted}
    os.environ.update(wanted)
    yield domain
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


def simulate_root(tmp_path_factory, name: str, seq: str, frames: int, seed: int):
    """A KITTI-layout root with one `regformer simulate` sequence (for module fixtures)."""
    from regformer_ros.cli.main import main
    root = tmp_path_factory.mktemp(name)
    assert main(["simulate", str(root), "--seq", seq, "--frames", str(frames), "--seed", str(seed),
                 "--quiet"]) == 0
    return root
