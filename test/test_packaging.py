"""Packaging proof: colcon builds the package as a ROS 2 workspace does, and the installed
``lib/regformer_ros/registration_node`` starts and shows up on the ROS graph."""
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent


def _copy_package(dst: Path) -> None:
    """Copy what a clone holds (tracked + untracked, not ignored) into a workspace src/."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard"], cwd=REPO, check=True,
                           capture_output=True, text=True).stdout.split()
    for f in files:
        src = REPO / f
        if src.is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / f)


@pytest.fixture(scope="module")
def install_space(tmp_path_factory):
    colcon = VENV_BIN / "colcon"
    if not colcon.exists():
        pytest.fail("colcon is not installed in the venv (requirements.txt pins colcon-core, colcon-ros)")
    ws = tmp_path_factory.mktemp("ws")
    _copy_package(ws / "src" / "regformer_ros")
    env = dict(os.environ, PATH=f"{VENV_BIN}:{os.environ['PATH']}")
    r = subprocess.run([str(colcon), "--log-base", "log", "build"],
                       cwd=ws, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return ws / "install"


def test_install_space_has_what_ros2_run_needs(install_space):
    pkg = install_space / "regformer_ros"
    assert (pkg / "share/ament_index/resource_index/packages/regformer_ros").is_file()
    assert (pkg / "share/regformer_ros/package.xml").is_file()
    assert (pkg / "share/regformer_ros/config/registration_node.yaml").is_file()
    assert (pkg / "share/regformer_ros/launch/registration.launch.py").is_file()
    exe = pkg / "lib/regformer_ros/registration_node"
    assert exe.is_file() and os.access(exe, os.X_OK)
    assert os.access(pkg / "lib/regformer_ros/regformer", os.X_OK)
    weights = list((REPO / "regformer_ros" / "weights").glob("*.pt")) if (REPO / "regformer_ros" / "weights").is_dir() else []
    for w in weights:
        assert list(pkg.glob(f"lib/python3*/site-packages/regformer_ros/weights/{w.name}")), w.name


def test_installed_node_starts_and_joins_the_graph(install_space, ros_domain_id):
    import rclpy

    env = dict(os.environ)
    setup = install_space / "setup.sh"
    # a namespace of its own: a node of an earlier test on this domain (or its participant,
    # still in discovery for a while after a kill) has the same name
    namespace = f"/packaging_{os.getpid()}"
    cmd = (f". {setup} && python3 -c 'import regformer_ros, sys; print(regformer_ros.__file__)' && "
           f"exec {install_space}/regformer_ros/lib/regformer_ros/registration_node "
           f"--ros-args -r __ns:={namespace} -p weights:=untrained")
    env["PATH"] = f"{VENV_BIN}:{env['PATH']}"
    proc = subprocess.Popen(["bash", "-c", cmd], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True,
                            cwd=install_space)
    rclpy.init()
    node = rclpy.create_node("packaging_probe")
    try:
        found = False
        deadline = time.time() + 60
        while time.time() < deadline and proc.poll() is None:
            if ("registration_node", namespace) in node.get_node_names_and_namespaces():
                found = True
                break
            rclpy.spin_once(node, timeout_sec=0.2)
    finally:
        node.destroy_node()
        rclpy.shutdown()
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGINT)
        try:
            out = proc.communicate(timeout=20)[0]
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out = proc.communicate()[0]
    assert found, f"registration_node never appeared in {namespace}:\n{out[-3000:]}"
    first = out.splitlines()[0] if out else ""
    assert first.startswith(str(install_space)), f"module not loaded from the install space:\n{out[-3000:]}"
