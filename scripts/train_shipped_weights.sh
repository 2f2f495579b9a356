#!/usr/bin/env bash
# How the shipped weights regformer_ros/weights/regformer_synthetic.pt were trained (2-core CPU).
#   Data: 16 synthetic sequences (seeds 1000-1015, 200 frames, 31,120 pairs at gaps 1-10),
#         validation on 16-17 (seeds 2000-2001), test on sim_test 00-02 (seeds 3000-3002).
#   Network: the paper's, with pose_solver=procrustes (each level aligns its soft
#   correspondences with a weighted Horn fit, then the paper's pose head adds its residual)
#   and the auxiliary correspondence loss (weight 1). The paper's pooled-regression head alone
#   collapsed to a constant predictor on this budget (docs/model_card.md, "The previous
#   weights (v3)").
#   No augmentation, dropout 0, batch 4, Adam 1e-3 (x0.7 every 0.2 epochs), 90 minutes, then
#   resumed for 20 more (the recorded run: 90 min to step 4618, then --resume auto --time-limit 20m).
# The paper-head runs that collapsed are kept in docs/training_runs/ (sim_v1, sim_v2).
# Usage: bash scripts/train_shipped_weights.sh   (resumes if .cache/runs/sim_v3 exists)
set -euo pipefail
cd "$(dirname "$0")/.."
R=.venv/bin/regformer
PY=.venv/bin/python
bash scripts/make_synthetic_dataset.sh
SEQS=$(seq -f %02g 0 15)
RUN=.cache/runs/sim_v3
$R train --root .cache/sim_train --train-seqs $SEQS --val-seqs 16 17 --gaps 1 2 3 4 5 6 7 8 9 10 \
  --val-gaps 1 10 --no-augment --batch-size 4 --lr 1e-3 --warmup-steps 100 --lr-step-epochs 0.2 \
  --dropout 0 --pose-solver procrustes --corr-loss 1 --val-every 400 --val-pairs 48 \
  --save-every 200 --workers 1 --threads 2 --time-limit ${TIME_LIMIT:-110m} --out $RUN --resume auto --quiet
# The recorded run's checkpoints were written by code two clean-ups older: a config key for a
# head normalisation that was tried and removed ('head_norm', always 'none' in this run) and a
# bias on the two score layers that are softmax-normalised (a softmax ignores a constant shift,
# so the bias never had a gradient or an effect). Dropping both changes no output.
$PY - "$RUN/best.pt" "$RUN/best_migrated.pt" <<'EOF'
import sys, torch
src, dst = sys.argv[1:3]
ck = torch.load(src, map_location="cpu", weights_only=False)
ck["config"].pop("head_norm", None)
drop = [k for k in ck["model"] if k.endswith(("confidence.bias", "cost.match.bias"))]
for k in drop:
    del ck["model"][k]
torch.save(ck, dst)
print(f"migrated {src} -> {dst}: dropped head_norm and {len(drop)} unused bias tensors")
EOF
$R train --export "$RUN/best_migrated.pt" regformer_ros/weights/regformer_synthetic.pt
$R eval --kitti .cache/sim_test --seqs 00 01 02 --gap 10 --out .cache/eval_gap10
$R eval --kitti .cache/sim_test --seqs 00 01 02 --gap 1 --out .cache/eval_gap1
for s in 00 01 02; do
  $R run --kitti .cache/sim_test --seq $s --gap 1 --out .cache/run_gap1_$s.txt --plot .cache/run_gap1_$s.png
done
