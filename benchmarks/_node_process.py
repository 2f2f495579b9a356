"""The registration node in its own process, for the benchmarks that feed it over DDS
(``fuzz.py``, ``soak.py``, ``node_rate.py``): one private ROS domain, Fast DDS, discovery on
this machine; and its RSS and CPU, per process and per thread, from /proc."""
from __future__ import annotations

import atexit
import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Optional, Sequence, Tuple

REPO = Path(__file__).resolve().parents[1]


def ros_env() -> dict:
    """One private ROS domain, Fast DDS, discovery on this machine: set in this process and
    returned as the environment of the processes it starts."""
    domain = 1 + os.getpid() % 100
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), RMW_IMPLEMENTATION="rmw_fastrtps_cpp",
               ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST", PYTHONUNBUFFERED="1")
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "RMW_IMPLEMENTATION",
                                           "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    return env


_STARTED: list = []      # every process started here, stopped at exit (Ctrl-C included)


def _stop_started() -> None:
    """At exit: SIGINT (SIGKILL after 10 s) to every group started here and still alive; a
    benchmark stopped with Ctrl-C must not leave its node (in its own session) running."""
    for proc in _STARTED:
        if proc.poll() is not None:
            continue
        try:
            os.killpg(proc.pid, signal.SIGINT)
            proc.wait(10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass


atexit.register(_stop_started)


def start_process(log_path, cmd: Sequence[str]) -> Tuple[subprocess.Popen, object]:
    """Start ``cmd`` in the private domain (``ros_env``), its output to ``log_path``, in its
    own process group (stopped at this process's exit if still running) -> (process, open
    log file)."""
    log = open(log_path, "w")
    proc = subprocess.Popen(list(cmd), env=ros_env(), stdout=log, stderr=subprocess.STDOUT,
                            cwd=REPO, start_new_session=True)
    _STARTED.append(proc)
    return proc, log


def start_node(log_path, params: Sequence[str], profile: Optional[str] = None,
               profile_period_s: float = 60.0) -> Tuple[subprocess.Popen, object]:
    """Start ``registration_node`` with ``-p NAME:=VALUE`` ``params``, its output to
    ``log_path``; sets this process's ROS environment to the same private domain. With
    ``profile`` (a JSON path) the node runs under ``_stack_sampler.py`` (where each thread
    spends its time, per ``profile_period_s`` window).

    Returns (process, open log file)."""
    cmd = [sys.executable, "-m", "regformer_ros.ros.node", "--ros-args"]
    if profile:
        cmd = [sys.executable, str(REPO / "benchmarks" / "_stack_sampler.py"), str(profile),
               str(profile_period_s), "--", "--ros-args"]
    for kv in params:
        cmd += ["-p", kv]
    return start_process(log_path, cmd)


def stop_node(node: subprocess.Popen, log) -> bool:
    """SIGINT (SIGKILL after 20 s) and close the log -> whether the node was still alive."""
    alive = node.poll() is None
    if alive:
        os.killpg(node.pid, signal.SIGINT)
        try:
            node.wait(20)
        except subprocess.TimeoutExpired:
            os.killpg(node.pid, signal.SIGKILL)
    log.close()
    return alive


# ---------------------------------------------------------- the node's CPU and memory (/proc)
def rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def descendants(pid: int) -> list:
    """The pids of ``pid``'s children, grandchildren, ... (from /proc/PID/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        for task in Path(f"/proc/{p}/task").glob("*"):
            try:
                kids = [int(x) for x in (task / "children").read_text().split()]
            except (OSError, ValueError):
                continue
            out += kids
            todo += kids
    return out


def rss_tree_mb(pid: int) -> float:
    """RSS of ``pid`` and of every process it started (the network lane's), MB."""
    total = 0.0
    for p in [pid] + descendants(pid):
        try:
            total += rss_mb(p)
        except OSError:
            pass
    return total


def _stat_cpu_s(raw: str) -> float:
    """utime + stime in seconds from a /proc/.../stat line."""
    fields = raw.rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def cpu_s(pid: int) -> float:
    return _stat_cpu_s(Path(f"/proc/{pid}/stat").read_text())


def thread_cpu_s(pid: int) -> dict:
    """{"name/tid": CPU seconds} of each thread of ``pid`` (from /proc/PID/task)."""
    out = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            raw = (task / "stat").read_text()
        except OSError:
            continue
        name = raw[raw.index("(") + 1:raw.rindex(")")]
        out[f"{name}/{task.name}"] = _stat_cpu_s(raw)
    return out
