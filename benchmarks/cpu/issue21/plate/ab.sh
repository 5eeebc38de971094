#!/usr/bin/env bash
# Alternating old/new A/B of `csm_bench speed` on one core (issue 21: the plate's contacts and
# the spikes). usage: ab.sh OLD_CHECKOUT NEW_CHECKOUT PYTHON OUTDIR ROUNDS WARMUP STEPS SCENE...
# Each run: taskset -c 1 (one core, so solver.cpu_threads resolves to 1), old then new per
# round and scene; JSON and text output per run in OUTDIR.
set -euo pipefail
old=$1; new=$2; py=$3; out=$4; rounds=$5; warm=$6; steps=$7; shift 7
mkdir -p "$out"
for scene in "$@"; do
  for r in $(seq 1 "$rounds"); do
    for side in old new; do
      dir=$old; [ "$side" = new ] && dir=$new
      name="${scene//:/_}_r${r}_${side}"
      ( cd "$out" && PYTHONPATH=$dir OMP_NUM_THREADS=1 taskset -c 1 "$py" -m csm_ros.bench.cli speed --scene "$scene" \
          --device cpu --warmup "$warm" --steps "$steps" --json "$name.json" > "$name.txt" 2>&1 )
      echo "$(date +%T) $name done"
    done
  done
done
