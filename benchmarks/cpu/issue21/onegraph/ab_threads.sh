#!/usr/bin/env bash
# Alternating old/new per-step times (../plate/step_cpu_time.py) at 1 thread (core 1) and at
# 2 threads (cores 0,1: solver.cpu_threads 0 = the affinity mask's cores).
# usage: ab_threads.sh OLD_CHECKOUT NEW_CHECKOUT PYTHON OUTDIR ROUNDS WARMUP STEPS SCENE...
set -euo pipefail
here=$(cd "$(dirname "$0")" && pwd)
old=$1; new=$2; py=$3; out=$4; rounds=$5; warm=$6; steps=$7; shift 7
mkdir -p "$out"
for r in $(seq 1 "$rounds"); do
  for scene in "$@"; do
    for cpus in 1 0,1; do
      for side in old new; do
        dir=$old; [ "$side" = new ] && dir=$new
        t=1; [ "$cpus" = 0,1 ] && t=2
        name="${scene}_t${t}_r${r}_${side}"
        ( cd "$out" && PYTHONPATH=$dir OMP_NUM_THREADS=1 taskset -c "$cpus" "$py" "$here/../plate/step_cpu_time.py" \
            "$scene" "$warm" "$steps" "$name.json" > "$name.txt" 2>&1 )
        echo "$(date +%T) $name $(tail -1 "$out/$name.txt")"
      done
    done
  done
done
