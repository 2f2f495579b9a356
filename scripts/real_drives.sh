#!/usr/bin/env bash
# Convert the two longer real drives of ../shared/data/README.md into KITTI-layout sequences
# under .cache/real/ (never committed), with their reference poses as ground truth:
#
#   .cache/real/kitti_raw/sequences/00   KITTI raw HDL-64E, 154 scans (udacity/SFND_Lidar_Obstacle_Detection @ ef15da2)
#   .cache/real/hdl32e/sequences/00      HDL-32E, 97 scans (cwchen1102/map_reconstruction @ 17edc8f)
#
# usage: bash scripts/real_drives.sh KITTI_RAW_GIT_DIR HDL32E_GIT_DIR
#   each argument is a clone (or bare git directory) of the repository named above; the
#   scans are read from the README's commit with `git show`, so nothing else of it is needed.
set -euo pipefail
cd "$(dirname "$0")/.."
if [ $# -ne 2 ]; then
  sed -n 2,12p "$0" | sed 's/^# \{0,1\}//'
  exit 2
fi
REFS=${SHARED_DATA:-../shared/data}/references
extract() {  # GIT_DIR COMMIT FILE_LIST OUT_DIR
  local git=$1 commit=$2 list=$3 out=$4
  mkdir -p "$out"
  while read -r f; do
    [ -z "$f" ] && continue
    [ -s "$out/$(basename "$f")" ] || git --git-dir="$git" show "$commit:$f" > "$out/$(basename "$f")"
  done < "$list"
}
gitdir() { if [ -d "$1/.git" ]; then echo "$1/.git"; else echo "$1"; fi; }

extract "$(gitdir "$1")" ef15da2 "$REFS/kitti_raw_154_files.txt" .cache/raw/kitti_raw_154
.venv/bin/regformer pcd2kitti .cache/raw/kitti_raw_154 .cache/real/kitti_raw --seq 00 \
  --list "$REFS/kitti_raw_154_files.txt" --poses "$REFS/kitti_raw_154_reference_poses.txt" \
  --rate 10 --overwrite
extract "$(gitdir "$2")" 17edc8f "$REFS/hdl32e_97_files.txt" .cache/raw/hdl32e_97
.venv/bin/regformer pcd2kitti .cache/raw/hdl32e_97 .cache/real/hdl32e --seq 00 \
  --list "$REFS/hdl32e_97_files.txt" --poses "$REFS/hdl32e_97_reference_poses.txt" \
  --rate 10 --overwrite
