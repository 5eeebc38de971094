#!/usr/bin/env bash
# Alternating old/new A/B of `csm_bench speed` on one core (issue 21 contacts).
# usage: [SCENES="a b"] ab.sh OLD_CHECKOUT NEW_CHECKOUT PYTHON OUTDIR ROUNDS [--profile]
# Each run: taskset -c 1 (one core, so solver.cpu_threads resolves to 1), 120 warm-up steps
# (every scene past its first fracture), 200 timed steps.
set -euo pipefail
old=$1; new=$2; py=$3; out=$4; rounds=$5; shift 5
mkdir -p "$out"
for scene in ${SCENES:-broken_heart projectile_plate_brittle fracturing_ball twisting_bar_fracture pile}; do
  warm=120
  [ "$scene" = twisting_bar_fracture ] && warm=260  # (it tears after about 240 steps)
  for r in $(seq 1 "$rounds"); do
    for side in old new; do
      dir=$old; [ "$side" = new ] && dir=$new
      ( cd "$dir" && PYTHONPATH=$dir OMP_NUM_THREADS=1 taskset -c 1 "$py" -m csm_ros.bench.cli speed --scene "$scene" \
          --device cpu --warmup "$warm" --steps 200 "$@" --json "$out/${scene}_r${r}_${side}.json" \
          > "$out/${scene}_r${r}_${side}.txt" 2>&1 )
      echo "$(date +%T) $scene round $r $side done"
    done
  done
done
