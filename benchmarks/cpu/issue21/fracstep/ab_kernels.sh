#!/usr/bin/env bash
# Alternating old/new runs of kernel_split.py on one core (core 1).
# usage: ab_kernels.sh OLD_CHECKOUT NEW_CHECKOUT PYTHON OUTDIR ROUNDS WARMUP STEPS SCENE
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
old=$1; new=$2; py=$3; out=$4; rounds=$5; warm=$6; steps=$7; scene=$8
mkdir -p "$out"
for r in $(seq 1 "$rounds"); do
  for side in old new; do
    dir=$old; [ "$side" = new ] && dir=$new
    name="${scene//:/_}_r${r}_${side}"
    PYTHONPATH=$dir OMP_NUM_THREADS=1 taskset -c 1 "$py" "$here/kernel_split.py" "$scene" "$warm" "$steps" 2>&1 \
      | grep -v '^Module\|^Warp\|^   \|CUDA' > "$out/$name.txt"
    echo "$(date +%T) $name $(grep 'stage kernels, changing' "$out/$name.txt")"
  done
done
