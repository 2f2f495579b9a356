#!/usr/bin/env bash
# The network alone (--refine none, the sensor detected) of one weight file on everything the
# adaptation issue measures, none of it trained on:
#   the held-out second halves of the real drives (written by benchmarks/adaptation_real.py into
#   .cache/adapt_hdl32e/heldout and .cache/adapt_kitti_raw/heldout), gaps 5 and 10;
#   the six real KITTI scans against their reference increments (gap 1);
#   fresh simulated towns, seeds 8401-8404 (random layouts, randomised sensors and drives,
#   100 frames; never trained on. They showed the forgetting that set the joint run's
#   rehearsal size, so 8411-8414 (docs/adaptation/README.md) are the clean check), gap 10.
# Prints one line per set and writes OUT/*.txt / *.json.
# Usage: bash scripts/eval_adaptation.sh WEIGHTS OUT
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -ne 2 ]; then sed -n 2,11p "$0" | sed 's/^# \{0,1\}//'; exit 2; fi
W=$1; OUT=$2
R=.venv/bin/regformer
FRESH=.cache/sim_fresh_8401
mkdir -p "$OUT"
for i in 1 2 3 4; do
  [ -f $FRESH/poses/0$i.txt ] || $R simulate $FRESH --seq 0$i --seed 840$i --frames 100 \
    --scene random --randomize --quiet
done
ev() {  # name root seqs gap [extra...]
  local name=$1 root=$2 seqs=$3 gap=$4; shift 4
  $R eval --kitti "$root" --seqs $seqs --gap "$gap" --weights "$W" --refine none \
    --backend eager --out "$OUT/$name" --json "$OUT/$name.json" --no-progress "$@" \
    > "$OUT/$name.txt" 2>&1
  echo "$name: $(grep '^overall' "$OUT/$name.txt" | tail -1)"
}
for d in hdl32e kitti_raw; do
  if [ -d .cache/adapt_$d/heldout ]; then
    for g in 5 10; do ev ${d}_heldout_gap$g .cache/adapt_$d/heldout 00 $g; done
  else
    echo "${d}_heldout: .cache/adapt_$d/heldout missing (run benchmarks/adaptation_real.py first)"
  fi
done
ev fresh_gap10 $FRESH "01 02 03 04" 10 --batch 4
.venv/bin/python benchmarks/real_kitti_check.py --weights "$W" > "$OUT/real_kitti.txt" 2>&1
echo "real KITTI scans: $(grep 'network alone' "$OUT/real_kitti.txt" | head -1)"
