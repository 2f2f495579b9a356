#!/usr/bin/env bash
# Generate the synthetic KITTI-layout data used to pre-train and evaluate the shipped weights.
#   train: sequences 00-15 (seeds 1000-1015), validation: 16-17 (seeds 2000-2001)  -> ROOT_TRAIN
#   test : sequences 00-02 (seeds 3000-3002), never used in training                -> ROOT_TEST
#   (test sequences are 300 frames, about 200 m: KITTI drift needs segments of 100 m and more)
# Usage: bash scripts/make_synthetic_dataset.sh [ROOT_TRAIN] [ROOT_TEST] [FRAMES_TRAIN] [FRAMES_TEST]
set -euo pipefail
cd "$(dirname "$0")/.."
TRAIN=${1:-.cache/sim_train}; TEST=${2:-.cache/sim_test}
NTRAIN=${3:-200}; NTEST=${4:-300}; NVAL=120
R=.venv/bin/regformer
for i in $(seq 0 15); do s=$(printf %02d "$i"); [ -f "$TRAIN/poses/$s.txt" ] || $R simulate "$TRAIN" --seq "$s" --frames "$NTRAIN" --seed $((1000 + i)) --quiet; done
for i in 16 17; do [ -f "$TRAIN/poses/$i.txt" ] || $R simulate "$TRAIN" --seq "$i" --frames "$NVAL" --seed $((2000 + i - 16)) --quiet; done
for i in 0 1 2; do s=$(printf %02d "$i"); [ "$(wc -l < "$TEST/poses/$s.txt" 2>/dev/null || echo 0)" -eq "$NTEST" ] || $R simulate "$TEST" --seq "$s" --frames "$NTEST" --seed $((3000 + i)) --overwrite --quiet; done
echo "synthetic data ready: $TRAIN (train 00-15, val 16-17), $TEST (test 00-02)"
