#!/bin/bash
# Control for issue 23 (docs/adaptation/README.md): the adaptation recipe of benchmarks/adaptation_real.py on its 12
# labelled kitti-preset rehearsal towns only, no real pairs: does the recipe itself forget the fresh towns?
# Needs .cache/adapt_joint_rehearse6_kitti (that script with --rehearse-towns 6 --rehearse-sensor kitti).
# Usage: bash scripts/adaptation_control_sim_only.sh
set -euo pipefail
case "${1:-}" in -h|--help) sed -n 2,5p "$0" | sed "s/^# //"; exit 0;; esac
cd "$(dirname "$0")/.."
R=.venv/bin/regformer
W=regformer_ros/weights/regformer_synthetic.pt
OUT=.cache/adapt_control_sim_only
mkdir -p $OUT
$R train --root .cache/adapt_joint_rehearse6_kitti/unlabelled --train-seqs 10 11 12 13 14 15 16 17 18 19 20 21 --val-seqs \
  --init $W --gaps 1 2 3 4 5 6 7 8 9 10 --batch-size 4 --lr 5e-5 --lr-decay 1 --dropout 0 --aug-yaw 5 --workers 1 --threads 2 \
  --sensor auto --save-every 50 --time-limit 30m --max-steps 955 --out $OUT/run --resume auto --quiet > $OUT/train.log 2>&1
$R train --export $OUT/run/last.pt $OUT/adapted.pt > /dev/null
E=docs/adaptation/eval
for F in 8411 8421; do
  $R eval --kitti .cache/sim_fresh_$F --seqs 01 02 03 04 --gap 10 --refine none --weights $OUT/adapted.pt --backend eager --batch 4 --no-progress --out $OUT/eval_$F --json $E/fresh${F}_control_sim_only.json > $E/fresh${F}_control_sim_only.txt 2>&1
done
.venv/bin/python benchmarks/real_kitti_check.py --weights $OUT/adapted.pt > $E/real_kitti_control_sim_only.txt 2>&1
for d in hdl32e kitti_raw; do
  $R eval --kitti .cache/adapt_joint_rehearse6_kitti/heldout --seqs $([ $d = hdl32e ] && echo 00 || echo 01) --gap $([ $d = hdl32e ] && echo 5 || echo 10) --refine none --weights $OUT/adapted.pt --backend eager --sensor $([ $d = hdl32e ] && echo hdl32e || echo hdl64e) --no-progress --out $OUT/eval_$d --json $E/${d}_heldout_control_sim_only.json > $E/${d}_heldout_control_sim_only.txt 2>&1
done
grep -H '^overall' $E/*control_sim_only.txt | awk '{print}' | tail -20
