#!/usr/bin/env bash
# Final states of the fracture scenes, old and new checkout, 1 and 2 host threads, compared.
# usage: same_state.sh OLD_CHECKOUT NEW_CHECKOUT PYTHON OUTDIR
set -u
here=$(cd "$(dirname "$0")" && pwd)
old=$1; new=$2; py=$3; out=$4
mkdir -p "$out"
cases=("ref:projectilePlateBrittleStrong 150" "twisting_bar_fracture 300" "broken_heart 120" "fracturing_ball 150"
       "ref:cubeSplitter 200 solver.profile=reference_2016")
for cs in "${cases[@]}"; do
  set -- $cs; scene=$1; steps=$2; shift 2
  for th in 1 2; do
    f="$out/$(echo "${scene}_${th}" | tr ':' '_')"
    for side in old new; do
      dir=$old; [ $side = new ] && dir=$new
      (cd "$dir" && PYTHONPATH=$dir "$py" "$here/dump_state.py" "$scene" "$steps" "$th" "${f}_$side.npz" "$@" 2>&1 | tail -1)
    done
    echo "$scene threads $th: $("$py" "$here/same_state.py" "${f}_old.npz" "${f}_new.npz")"
  done
done
