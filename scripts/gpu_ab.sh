#!/usr/bin/env bash
# A/B of the solver on one machine, in one call: `csm_bench speed` of the working tree against
# another commit's solver, scene by scene, the two alternating (compare speeds only within one
# machine and one run). Prepare the other commit first (its csm_ros only; .ab_base/ is ignored
# by git, so carry it explicitly to a GPU machine):
#   rm -rf .ab_base && mkdir .ab_base && git archive REV csm_ros | tar x -C .ab_base &&
#     git rev-parse --short REV > .ab_base/REVISION
# (the run headers of the base name this checkout's commit: .ab_base/REVISION says which it is)
# Usage: scripts/gpu_ab.sh [--device DEV] [--steps N] [--rounds R] [SCENE ...]
# (default cuda:0, 600 steps, 1 round, broken_heart twisting_bar_fracture fracturing_ball bar).
# Prints one summary line per run and writes each run's text to ${RESULTS:-gpu_out}/ab/.
set -uo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
device=cuda:0; steps=600; rounds=1
while [[ $# -gt 0 && "$1" == --* ]]; do
  case "$1" in
    --device) device="$2"; shift 2 ;;
    --steps) steps="$2"; shift 2 ;;
    --rounds) rounds="$2"; shift 2 ;;
    *) echo "unknown option $1" >&2; exit 2 ;;
  esac
done
scenes=("$@"); [[ ${#scenes[@]} -gt 0 ]] || scenes=(broken_heart twisting_bar_fracture fracturing_ball bar)
[[ -d .ab_base/csm_ros ]] || { echo "no .ab_base/csm_ros: see the header of $0" >&2; exit 2; }
mkdir -p "${RESULTS:-gpu_out}/ab"; res="$(cd "${RESULTS:-gpu_out}/ab" && pwd)"
py="${PYTHON:-python3}"; [[ "$py" == */* ]] && py="$(cd "$(dirname "$py")" && pwd)/$(basename "$py")"
here="$PWD"
echo "base: .ab_base = $(cat .ab_base/REVISION 2>/dev/null || echo 'unknown revision'); tree: $(git log -1 --format=%h 2>/dev/null)$(git diff --quiet 2>/dev/null || echo ' + changes')" | tee "$res/README.txt"
# the other solver runs from its own folder (python -m puts the working directory first on the
# path); scene files resolve against this checkout's ../shared either way
export CSM_REFERENCE_DIR="${CSM_REFERENCE_DIR:-$here/../shared/reference/scenes}"
run() {  # run TAG DIR SCENE
  (cd "$2" && PYTHONPATH="$2${PYTHONPATH:+:$PYTHONPATH}" timeout 180 "$py" -m csm_ros.bench.cli speed --scene "$3" \
     --device "$device" --steps "$steps" --warmup 20 2>&1 | grep -v '^Module' > "$res/$1_$3.txt")
  echo "$1 $(grep -A2 '^scene' "$res/$1_$3.txt" | tail -1)"
}
for ((r = 1; r <= rounds; r++)); do
  for s in "${scenes[@]}"; do
    run "base$r" "$here/.ab_base" "$s"
    run "tree$r" "$here" "$s"
  done
done
