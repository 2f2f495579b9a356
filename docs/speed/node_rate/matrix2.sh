set -u
cd /work/main
OUT=docs/speed/node_rate
mkdir -p $OUT
run() { local label=$1 repo=$2 input=$3; shift 3
  (cd $repo && .venv/bin/python benchmarks/node_rate.py --input $input --scans 80 --out /tmp/nr_$label "$@" 2>&1 | grep -v "^wrote" | sed "s/^/$label  /")
  cp /tmp/nr_$label/node_rate.json $OUT/${label}_$(echo $input | cut -d= -f1).json; }
for spec in "kitti_raw=/work/main/.cache/real/kitti_raw --busy 0 1 2" "hdl32e=/work/main/.cache/real/hdl32e --busy 0 1" "sim=sim --busy 0 1" "kitti64=/work/shared/data/kitti00_frames0-5 --busy 0"; do
  set -- $spec
  run before /tmp/before "$@"
  run after /work/main "$@"
  run on_demand /work/main "$@" --param network:=on_demand
done
echo "== offline regformer run, real KITTI raw HDL-64E (154 scans), back to back"
for r in 1 2; do
 (cd /tmp/before && .venv/bin/regformer run --kitti /work/main/.cache/real/kitti_raw --seq 00 --out /tmp/rb --no-progress 2>&1 | grep -E "^registration|pipeline pairs" | sed "s/^/before r$r  /")
 (cd /work/main && .venv/bin/regformer run --kitti .cache/real/kitti_raw --seq 00 --out /tmp/ra --no-progress 2>&1 | grep -E "^registration|pipeline pairs" | sed "s/^/after r$r  /")
 (cd /work/main && .venv/bin/regformer run --kitti .cache/real/kitti_raw --seq 00 --out /tmp/ro --no-progress --network on_demand 2>&1 | grep -E "^registration|pipeline pairs" | sed "s/^/on_demand r$r  /")
done
echo done
