#!/usr/bin/env bash
# Generate the domain-randomised synthetic data of the second training run (issue 10).
#   train: 00-23 random layouts + randomised sensor and drive (seeds 1100-1123, 200 frames)
#          24-31 the original street (seeds 1000-1007, 200 frames: what the first weights knew)
#   val  : 32-35 random + randomised (seeds 2100-2103, 120 frames)                -> ROOT_TRAIN
#   test : 00-03 random + randomised (seeds 7100-7103, 200 frames), never trained on -> ROOT_TEST
# Sequences already written in full are kept (a cut-off one is written again). Two at a time (the simulator is single-threaded numpy).
# Usage: bash scripts/make_randomized_dataset.sh [ROOT_TRAIN] [ROOT_TEST]
set -euo pipefail
cd "$(dirname "$0")/.."
TRAIN=${1:-.cache/sim_rand}; TEST=${2:-.cache/sim_rand_heldout}
R=.venv/bin/regformer
jobs() {
  for i in $(seq 0 23); do echo "$TRAIN $i $((1100 + i)) 200 --scene random --randomize"; done
  for i in $(seq 24 31); do echo "$TRAIN $i $((1000 + i - 24)) 200 --scene street"; done
  for i in $(seq 32 35); do echo "$TRAIN $i $((2100 + i - 32)) 120 --scene random --randomize"; done
  for i in $(seq 0 3); do echo "$TEST $i $((7100 + i)) 200 --scene random --randomize"; done
}
jobs | OMP_NUM_THREADS=1 xargs -P 2 -L 1 sh -c '
  s=$(printf %02d "$1")
  [ "$(ls "$0/sequences/$s/velodyne" 2>/dev/null | wc -l)" -eq "$3" ] && [ -f "$0/poses/$s.txt" ] && exit 0
  '"$R"' simulate "$0" --seq "$s" --seed "$2" --frames "$3" --overwrite --quiet "$4" "$5" ${6:+"$6"}'
echo "randomised data ready: $TRAIN (train 00-31, val 32-35), $TEST (test 00-03)"
