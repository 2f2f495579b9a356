#!/usr/bin/env bash
# Network-alone figures of a weight file on data never trained on (issue 10's targets), plus the
# pipeline on the randomised towns and the six real KITTI scans. Writes OUT/*.json and OUT/*.txt.
#   street towns     .cache/sim_heldout       seeds 7000-7002 (the original street, 300 frames)
#   randomised towns .cache/sim_rand_heldout  seeds 7100-7103 (random layouts + randomisation)
# Usage: bash scripts/eval_network.sh WEIGHTS OUT   (data: scripts/make_randomized_dataset.sh;
#        the street towns: regformer simulate .cache/sim_heldout --seq 0N --seed 700N --frames 300)
set -euo pipefail
cd "$(dirname "$0")/.."
W=${1:-default}; OUT=${2:-.cache/eval_network}
R=.venv/bin/regformer
mkdir -p "$OUT"
for i in 0 1 2; do
  [ -f .cache/sim_heldout/poses/0$i.txt ] || $R simulate .cache/sim_heldout --seq 0$i --seed 700$i --frames 300 --quiet
done
ev() {  # name root seqs gap [extra...]
  local name=$1 root=$2 seqs=$3 gap=$4; shift 4
  $R eval --kitti "$root" --seqs $seqs --gap "$gap" --weights "$W" --out "$OUT/$name" \
    --json "$OUT/$name.json" --no-progress "$@" > "$OUT/$name.txt" 2>&1
  echo "$name: $(grep '^overall' "$OUT/$name.txt" | tail -1)"
}
ev street_gap10 .cache/sim_heldout "00 01 02" 10 --refine none --batch 4
ev street_gap1 .cache/sim_heldout "00 01 02" 1 --refine none --batch 4 --stride 3
ev rand_gap10 .cache/sim_rand_heldout "00 01 02 03" 10 --refine none --batch 4
ev rand_gap1 .cache/sim_rand_heldout "00 01 02 03" 1 --refine none --batch 4 --stride 2
ev rand_gap10_pipeline .cache/sim_rand_heldout "00 01 02 03" 10 --stride 4
.venv/bin/python benchmarks/real_kitti_check.py --weights "$W" > "$OUT/real_kitti.txt" 2>&1
grep "network alone\|worst" "$OUT/real_kitti.txt"
