#!/usr/bin/env bash
# Generate the domain-randomised synthetic data of the second training run (issue 10): train
# 00-31 and val 32-35 in ROOT_TRAIN, test 00-03 (never trained on) in ROOT_TEST; seeds, scenes
# and lengths in regformer_ros/data/recipes.py, their one home.
# Sequences already written in full are kept (a cut-off one is written again). Two at a time (the simulator is single-threaded numpy).
# Usage: bash scripts/make_randomized_dataset.sh [ROOT_TRAIN] [ROOT_TEST]
set -euo pipefail
cd "$(dirname "$0")/.."
TRAIN=${1:-.cache/sim_rand}; TEST=${2:-.cache/sim_rand_heldout}
R=.venv/bin/regformer
jobs() { .venv/bin/python -m regformer_ros.data.recipes "$TRAIN" "$TEST"; }   # the recipe's one home
jobs | OMP_NUM_THREADS=1 xargs -P 2 -L 1 sh -c '
  s=$(printf %02d "$1")
  [ "$(ls "$0/sequences/$s/velodyne" 2>/dev/null | wc -l)" -eq "$3" ] && [ -f "$0/poses/$s.txt" ] && exit 0
  '"$R"' simulate "$0" --seq "$s" --seed "$2" --frames "$3" --overwrite --quiet "$4" "$5" ${6:+"$6"}'
echo "randomised data ready: $TRAIN (train 00-31, val 32-35), $TEST (test 00-03)"
