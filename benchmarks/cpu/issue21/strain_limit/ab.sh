#!/usr/bin/env bash
# Alternating rounds old / new on one core (taskset -c ${CORE:-1}), issue 21 strain limiting:
# loops.py (the passes' CPU time), step_cpu_time.py (CPU time per step, steps 20-319) and
# csm_bench speed (wall time, 100 steps after 60) on each scene.
# usage: ab.sh OLD_CHECKOUT NEW_CHECKOUT PYTHON OUTDIR ROUNDS SCENE...
# (OLD_CHECKOUT: main before the change, loops.py runs there with --before; set CSM_REFERENCE_DIR
# for ref: scenes when a checkout has no ../shared next to it)
set -u
old=$1; new=$2; py=$3; out=$4; rounds=$5; shift 5
here=$(cd "$(dirname "$0")" && pwd)
mkdir -p "$out/speed" "$out/cpu_time"
for r in $(seq 1 "$rounds"); do
  for v in old new; do
    if [ $v = old ]; then dir=$old; flag=--before; else dir=$new; flag=; fi
    (cd "$dir" && PYTHONPATH=. taskset -c "${CORE:-1}" "$py" "$here/loops.py" $flag) > "$out/cpu_time/loops_${v}_r$r.txt" 2>/dev/null
    for scene in "$@"; do
      name=${scene/ref:/ref_}
      (cd "$dir" && PYTHONPATH=. taskset -c "${CORE:-1}" "$py" "$here/step_cpu_time.py" "$scene" 320 20 | tail -1) \
        >> "$out/cpu_time/cpu_${v}_r$r.jsonl" 2>/dev/null
      (cd "$dir" && PYTHONPATH=. taskset -c "${CORE:-1}" "$py" -m csm_ros.bench.cli speed --scene "$scene" --device cpu \
        --steps 100 --warmup 60 --json "$out/speed/${name}_${v}_r$r.json") > /dev/null 2>&1
    done
    echo "$(date +%T) $v round $r done"
  done
done
