#!/usr/bin/env bash
# Alternating old/new per-step CPU times (step_cpu_time.py) on one core (core 1).
# usage: [STEP_ARGS=--settle] ab_cpu.sh OLD_CHECKOUT NEW_CHECKOUT PYTHON OUTDIR ROUNDS WARMUP STEPS SCENE...
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
old=$1; new=$2; py=$3; out=$4; rounds=$5; warm=$6; steps=$7; shift 7
mkdir -p "$out"
for scene in "$@"; do
  for r in $(seq 1 "$rounds"); do
    for side in old new; do
      dir=$old; [ "$side" = new ] && dir=$new
      name="${scene//:/_}_r${r}_${side}"
      ( cd "$out" && PYTHONPATH=$dir OMP_NUM_THREADS=1 taskset -c 1 "$py" "$here/step_cpu_time.py" "$scene" "$warm" "$steps" \
          "$name.json" ${STEP_ARGS:-} > "$name.txt" 2>&1 )
      echo "$(date +%T) $name $(tail -1 "$out/$name.txt")"
    done
  done
done
