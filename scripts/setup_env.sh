#!/usr/bin/env bash
# Create (or reuse) the project's virtual environment at .venv/ with every dependency pinned
# in requirements.txt, and install this package into it in editable mode.
# Reused as is when it is complete: the marker records the hash of requirements.txt and setup.py.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
want=$(cat requirements.txt setup.py | sha256sum | cut -d' ' -f1)
marker=.venv/.regformer_env_complete
if [ -f "$marker" ] && [ "$(cat "$marker")" = "$want" ] && .venv/bin/python -c "import torch, rclpy, rosbags, small_gicp, regformer_ros" 2>/dev/null; then
  exit 0
fi
echo "[setup] creating .venv with pinned dependencies (requirements.txt) ..." >&2
"$PY" -m venv .venv
.venv/bin/python -m pip install -q --disable-pip-version-check -r requirements.txt
.venv/bin/python -m pip install -q --disable-pip-version-check --no-deps --no-build-isolation -e . --config-settings editable_mode=compat
.venv/bin/python -c "import torch, rclpy, rosbags, small_gicp, regformer_ros; print('[setup] torch', torch.__version__, '| rclpy ok | rosbags ok | small_gicp ok')" >&2
echo "$want" > "$marker"
