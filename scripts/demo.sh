#!/usr/bin/env bash
# Set up .venv (reused when complete) and run the demo on built-in (generated) data.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
exec .venv/bin/regformer demo "$@"
