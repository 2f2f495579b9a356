#!/usr/bin/env bash
# How the shipped weights regformer_ros/weights/regformer_synthetic.pt (v4) were trained
# (2-core CPU, 88 minutes; issue 10).
#   Start: the previous shipped weights (v3, docs/training_runs/sim_v3/regformer_synthetic_v3.pt,
#          trained by scripts/train_shipped_weights.sh on the original street only).
#   Data:  scripts/make_randomized_dataset.sh: 24 domain-randomised sequences (random layouts,
#          randomised sensor, mount and drive; seeds 1100-1123) + 8 of the original street
#          (seeds 1000-1007), 200 frames each, all pairs at gaps 1-10, 12 and 15 (74,176 pairs);
#          source rotation augmentation yaw +-15 deg, pitch / roll +-1 deg.
#   Validation: 200 pairs of 4 randomised sequences (seeds 2100-2103) at gaps 1 and 10.
#   Recipe: Procrustes solver + correspondence loss, dropout 0, batch 4, Adam 3e-4 with 50
#          warm-up steps, x0.7 every 0.05 epoch (927 steps), floor 1e-5.
# Usage: bash scripts/train_weights_v4.sh   (resumes if .cache/runs/sim_v4 exists)
set -euo pipefail
cd "$(dirname "$0")/.."
R=.venv/bin/regformer
bash scripts/make_randomized_dataset.sh
RUN=.cache/runs/sim_v4
$R train --root .cache/sim_rand --train-seqs $(seq -f %02g 0 31) --val-seqs 32 33 34 35 \
  --gaps 1 2 3 4 5 6 7 8 9 10 12 15 --val-gaps 1 10 --aug-yaw 15 --aug-tilt 1 \
  --init docs/training_runs/sim_v3/regformer_synthetic_v3.pt --pose-solver procrustes --corr-loss 1 \
  --dropout 0 --batch-size 4 --lr 3e-4 --warmup-steps 50 --lr-step-epochs 0.05 --lr-decay 0.7 \
  --lr-floor 1e-5 --val-every 800 --val-pairs 200 --save-every 200 --workers 1 --threads 2 \
  --time-limit ${TIME_LIMIT:-88m} --out $RUN --resume auto --quiet
$R train --export "$RUN/best.pt" regformer_ros/weights/regformer_synthetic.pt
bash scripts/eval_network.sh regformer_ros/weights/regformer_synthetic.pt docs/training_runs/eval_v4
