#!/usr/bin/env bash
# Final states of main and of this branch, 1 and 2 host threads, compared byte for byte.
# usage: bit_identity.sh OLD_CHECKOUT NEW_CHECKOUT PYTHON OUTDIR
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
old=$1; new=$2; py=$3; out=$4
mkdir -p "$out"
for spec in drop_with_hold:300 fracturing_ball:150 broken_heart:120 ref:projectilePlateBrittleStrong:150 \
            twisting_bar_fracture:300 ref:cubeBendPlastic:150; do
  scene=${spec%:*}; n=${spec##*:}
  for th in 1 2; do
    cores=1; [ "$th" = 2 ] && cores=0,1
    for side in old new; do
      dir=$old; [ "$side" = new ] && dir=$new
      PYTHONPATH=$dir taskset -c $cores "$py" "$here/final_state.py" "$scene" "$n" "$th" "$out/${side}_${scene//:/_}_t$th.npz" | tail -1
    done
    "$py" "$here/same_state.py" "$out/old_${scene//:/_}_t$th.npz" "$out/new_${scene//:/_}_t$th.npz"
  done
done
