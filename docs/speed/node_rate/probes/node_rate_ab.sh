#!/usr/bin/env bash
# Before / after of the node's rate on the real KITTI raw drive, interleaved run by run (this
# machine's speed drifts by up to 2x within minutes): for each round and load, the code at
# BEFORE (a git worktree of an older commit), this checkout, this checkout with the no-GIL
# runner moved away ("after_gil_held"), and this checkout with network:=on_demand. Then
# `regformer run` over the drive offline, alternating. Writes OUT/*.json; prints one line a run.
#
#   git worktree add /tmp/before 6f60c36 && cp benchmarks/node_rate.py benchmarks/_node_process.py /tmp/before/benchmarks/
#   ln -s "$PWD/.venv" /tmp/before/.venv
#   bash docs/speed/node_rate/probes/node_rate_ab.sh /tmp/before 3 docs/speed/node_rate/interleaved
set -u
cd "$(dirname "$0")/../../../.."
BEFORE=${1:?usage: node_rate_ab.sh BEFORE_WORKTREE [ROUNDS] [OUT]}; ROUNDS=${2:-3}; OUT=${3:-node_rate_ab}
HERE=$PWD
DRIVE=$HERE/.cache/real/kitti_raw
N=${REGFORMER_CACHE:-$HOME/.cache/regformer_ros}/nogil
mkdir -p "$OUT"
one() { local label=$1 repo=$2 busy=$3; shift 3
  (cd "$repo" && "$HERE/.venv/bin/python" benchmarks/node_rate.py --input "kitti_raw=$DRIVE" \
     --busy "$busy" --scans 80 --out "/tmp/ab_$label" "$@" 2>&1 | head -1 | sed "s/^/$label r$r  /")
  cp "/tmp/ab_$label/node_rate.json" "$OUT/${label}_busy${busy}_r$r.json"; }
for r in $(seq "$ROUNDS"); do
  for busy in 0 1; do
    one before "$BEFORE" "$busy"
    one after "$HERE" "$busy"
    mv "$N" "${N}_off"; one after_gil_held "$HERE" "$busy"; mv "${N}_off" "$N"
    one on_demand "$HERE" "$busy" --param network:=on_demand
  done
done
echo "== offline: regformer run over the real KITTI raw HDL-64E drive (154 scans), alternating"
for r in 1 2; do
  for label in before after on_demand; do
    repo=$HERE; extra=""; [ "$label" = before ] && repo=$BEFORE
    [ "$label" = on_demand ] && extra="--network on_demand"
    (cd "$repo" && "$HERE/.venv/bin/python" -m regformer_ros.cli.main run --kitti "$DRIVE" --seq 00 \
       --out "/tmp/off_$label" --no-progress $extra 2>&1 \
       | grep -E "^registration|pipeline pairs|pipeline traj" | sed "s/^/$label r$r  /")
  done
done
