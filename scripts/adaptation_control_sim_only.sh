#!/bin/bash
# Control for issue 23 (docs/adaptation/README.md): the adaptation recipe of benchmarks/adaptation_real.py on its 12
# labelled kitti-preset rehearsal towns only, no real pairs: does the recipe itself forget the fresh towns?
# Needs .cache/adapt_joint_rehearse6_kitti (that script with --rehearse-towns 6 --rehearse-sensor kitti).
# Usage: bash scripts/adaptation_control_sim_only.sh
set -euo pipefail
case "${1:-}" in -h|--help) sed -n 2,5p "$0" | sed "s/^# //"; exit 0;; esac
cd "$(dirname "$0")/.."
R=.venv/bin/regformer
OUT=.cache/adapt_control_sim_only
mkdir -p $OUT
# the recipe's one home: benchmarks/_adaptation.fine_tune (as adaptation_real.py calls it)
.venv/bin/python - <<'PY' > $OUT/train.log 2>&1
import sys
from pathlib import Path
sys.path.insert(0, "benchmarks")
import _adaptation
from adaptation_real import DEFAULT_WEIGHTS
out = Path(".cache/adapt_control_sim_only")
_adaptation.fine_tune(Path(".cache/adapt_joint_rehearse6_kitti/unlabelled"),
                      [str(s) for s in range(10, 22)], DEFAULT_WEIGHTS, range(1, 11), 5e-5, 2,
                      out / "run", out / "adapted.pt",
                      extra=["--sensor", "auto", "--save-every", "50", "--time-limit", "30m",
                             "--max-steps", "955"])
PY
W=$OUT/adapted.pt
E=docs/adaptation/eval
ev() {  # name root seq gap [extra...]
  local name=$1 root=$2 seqs=$3 gap=$4; shift 4
  $R eval --kitti "$root" --seqs $seqs --gap "$gap" --refine none --weights $W --backend eager \
    --no-progress --out $OUT/eval_$name --json $E/${name}_control_sim_only.json "$@" \
    > $E/${name}_control_sim_only.txt 2>&1
}
for F in 8411 8421; do ev fresh$F .cache/sim_fresh_$F "01 02 03 04" 10 --batch 4; done
ev hdl32e_heldout .cache/adapt_joint_rehearse6_kitti/heldout 00 5 --sensor hdl32e
ev kitti_raw_heldout .cache/adapt_joint_rehearse6_kitti/heldout 01 10 --sensor hdl64e
.venv/bin/python benchmarks/real_kitti_check.py --weights $W > $E/real_kitti_control_sim_only.txt 2>&1
grep -H '^overall     0' $E/*control_sim_only.txt
