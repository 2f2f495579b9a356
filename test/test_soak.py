"""The soak benchmark end to end for a few seconds, over the shipped Fast DDS profile for large
clouds (shared memory only): the node in its own process gets the clouds and publishes
odometry, and the summary reports what the soak figures of docs/reliability/README.md are made
of."""
import json
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def test_soak_runs_over_the_large_data_profile(tmp_path):
    xml = REPO / "config" / "fastdds_large_data.xml"
    out = tmp_path / "soak"
    proc = subprocess.run(
        [sys.executable, str(REPO / "benchmarks" / "soak.py"), "--duration", "8",
         "--frames", "12", "--sample", "2", "--dds-profile", str(xml), "--out", str(out)],
        capture_output=True, text=True, timeout=300, cwd=REPO)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    res = json.loads((out / "soak.json").read_text())
    assert res["dds_profile"] == str(xml)
    assert res["crashes"] == 0 and res["non_finite_poses"] == 0
    assert res["odometry"] >= 10, res          # 80 clouds sent; the node keeps up with some
    assert res["garbage_steps"] == 0
    s = res["samples"][-1]
    assert s["stages_ms"]["process"] > 0 and s["threads_pct"]
    assert s["publish_late_ms_p99"] is not None
    assert (out / "soak.png").stat().st_size > 0
