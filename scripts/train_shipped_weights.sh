#!/usr/bin/env bash
# The training recipe tried for the shipped weights on a 2-core CPU (it collapsed; see the
# README section "Shipped weights: status"). Success would export regformer_ros/weights/regformer_synthetic.pt.
# Phase 1: paper settings (dropout 0.5), no augmentation, mixed gaps 1-10, 1000 steps of batch 4.
# Phase 2: from phase 1, dropout 0 (the paper's 0.5 slows a run this short), until the time limit.
# Then export the best checkpoint (fp16 storage, about 3 MB) and evaluate on the held-out seeds.
set -euo pipefail
cd "$(dirname "$0")/.."
R=.venv/bin/regformer
bash scripts/make_synthetic_dataset.sh
SEQS=$(seq -f %02g 0 15)
COMMON="--root .cache/sim_train --train-seqs $SEQS --val-seqs 16 17 --gaps 1 2 3 4 5 6 7 8 9 10 \
  --val-gaps 1 10 --no-augment --batch-size 4 --lr 1e-3 --val-every 500 --val-pairs 48 \
  --save-every 200 --workers 1 --threads 2 --quiet"
# (the recorded run stopped phase 1 by signal at step 1040, and phase 2 after 773 steps)
$R train $COMMON --warmup-steps 200 --lr-step-epochs 0.1 --max-steps 1000 --out .cache/runs/sim_v1 --resume auto
$R train $COMMON --dropout 0 --init .cache/runs/sim_v1/last.pt --warmup-steps 50 --lr-step-epochs 0.08 \
  --time-limit 55m --out .cache/runs/sim_v2 --resume auto
$R train --export .cache/runs/sim_v2/best.pt regformer_ros/weights/regformer_synthetic.pt
$R eval --kitti .cache/sim_test --seqs 00 01 02 --gap 10 --out .cache/eval_gap10
$R eval --kitti .cache/sim_test --seqs 00 01 02 --gap 1 --out .cache/eval_gap1
