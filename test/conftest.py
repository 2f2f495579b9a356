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


class RosTestNode:
    """The test side of a ROS graph: its own rclpy context (on the test's domain), one node
    and a single-threaded executor. ``spin_until`` waits on a condition, never a fixed sleep."""

    def __init__(self, domain: int, name: str):
        import rclpy
        from rclpy.context import Context
        from rclpy.executors import SingleThreadedExecutor

        self.ctx = Context()
        rclpy.init(context=self.ctx, domain_id=domain)
        self.node = rclpy.create_node(f"{name}_{os.getpid()}", context=self.ctx)
        self.executor = SingleThreadedExecutor(context=self.ctx)
        self.executor.add_node(self.node)

    def spin_until(self, pred, timeout: float, step: float = 0.05, stop=None) -> bool:
        """Spin until ``pred()`` holds (True) or ``timeout`` seconds pass or ``stop()`` holds
        (False)."""
        import time

        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if pred():
                return True
            if stop is not None and stop():
                return False
            self.executor.spin_once(timeout_sec=step)
        return bool(pred())

    def close(self) -> None:
        import rclpy

        self.node.destroy_node()
        rclpy.try_shutdown(context=self.ctx)


@pytest.fixture
def ros_test_node(ros_domain_id):
    """Factory: ``ros_test_node(name)`` -> a RosTestNode on this run's domain, closed after
    the test."""
    made = []

    def make(name: str) -> RosTestNode:
        made.append(RosTestNode(ros_domain_id, name))
        return made[-1]

    yield make
    for n in made:
        n.close()
