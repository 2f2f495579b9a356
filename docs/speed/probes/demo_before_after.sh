#!/usr/bin/env bash
# The demo (node at 10 Hz over DDS) with an older checkout and with this one, back to back.
#   bash docs/speed/probes/demo_before_after.sh /tmp/before [OUT_DIR] [ROUNDS]
# /tmp/before: e.g. `git worktree add /tmp/before e2d9506`. Runs: before; this checkout with
# the eager network; this checkout with the compiled network (built first if missing).
set -euo pipefail
cd "$(dirname "$0")/../../.."
BEFORE=${1:?usage: demo_before_after.sh BEFORE_CHECKOUT [OUT_DIR]}
OUT=${2:-docs/speed/demo}
PY=$PWD/.venv/bin/python
HERE=$PWD
ROUNDS=${3:-2}
for r in $(seq 1 "$ROUNDS"); do
  mkdir -p "$OUT/r$r"
  echo "== round $r: before ($BEFORE)"
  # run from the old checkout so that its package (not this one) is imported, node included
  (cd "$BEFORE" && PYTHONPATH="$BEFORE" $PY -m regformer_ros.cli.main demo --cache "$HERE/.cache/demo" \
     --out "$HERE/$OUT/r$r/before" | tail -12 | tee "$HERE/$OUT/r$r/before.txt")
  echo "== round $r: after, eager"
  $PY -m regformer_ros.cli.main demo --backend eager --out "$OUT/r$r/after_eager" | tail -12 | tee "$OUT/r$r/after_eager.txt"
  echo "== round $r: after, compiled"
  $PY -m regformer_ros.cli.main demo --out "$OUT/r$r/after_compiled" | tail -12 | tee "$OUT/r$r/after_compiled.txt"
done
