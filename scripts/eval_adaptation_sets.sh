#!/usr/bin/env bash
# The network alone (--refine none, --heading auto) of one weight file on the sets issue 23
# reports, none of them trained on:
#   the held-out second halves of both real drives (HELDOUT: a benchmarks/adaptation_real.py
#   work folder's heldout/, sequence 00 = HDL-32E, 01 = KITTI raw), gaps 5 and 10;
#   fresh simulated towns 8411-8414, 8421-8424, 8701-8704, 8711-8714 (regformer simulate
#   .cache/sim_fresh_F --seq 0N --seed F+N-1 --frames 100 --scene random --randomize), gap 10;
#   the six real KITTI scans (benchmarks/real_kitti_check.py, gap 1).
# Writes docs/adaptation/eval/<set>_TAG.{txt,json} and prints the level-0 rows.
#   FRESH="9811 9821 9831" picks other fresh sets (made the same way) instead.
# Usage: [FRESH="F1 F2 .."] bash scripts/eval_adaptation_sets.sh WEIGHTS TAG [HELDOUT]
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -lt 2 ]; then sed -n 2,12p "$0" | sed 's/^# \{0,1\}//'; exit 2; fi
W=$1; T=$2; H=${3:-.cache/adapt_joint_rehearse6_kitti/heldout}
E=docs/adaptation/eval; R=.venv/bin/regformer
mkdir -p $E
for F in ${FRESH:-8411 8421 8701 8711}; do
  for n in 1 2 3 4; do
    [ -f .cache/sim_fresh_$F/poses/0$n.txt ] || $R simulate .cache/sim_fresh_$F --seq 0$n \
      --seed $((F + n - 1)) --frames 100 --scene random --randomize --quiet
  done
  $R eval --kitti .cache/sim_fresh_$F --seqs 01 02 03 04 --gap 10 --refine none --weights "$W" \
    --backend eager --no-progress --batch 4 --out /tmp/ev_${T}_$F --json $E/fresh${F}_$T.json \
    > $E/fresh${F}_$T.txt 2>&1
done
for s in 00 01; do
  for g in 5 10; do
    $R eval --kitti "$H" --seqs $s --gap $g --refine none --weights "$W" --backend eager \
      --no-progress --out /tmp/ev_${T}_h${s}_$g --json $E/heldout${s}_g${g}_$T.json \
      > $E/heldout${s}_g${g}_$T.txt 2>&1
  done
done
.venv/bin/python benchmarks/real_kitti_check.py --weights "$W" > $E/real_kitti_$T.txt 2>&1
grep -H '^overall     0' $E/fresh*_$T.txt $E/heldout*_$T.txt
grep 'network alone' $E/real_kitti_$T.txt
