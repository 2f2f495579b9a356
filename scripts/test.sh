#!/usr/bin/env bash
# Set up .venv (reused when complete) and run the whole test suite.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup_env.sh
exec .venv/bin/python -m pytest -q -p no:cacheprovider test "$@"
