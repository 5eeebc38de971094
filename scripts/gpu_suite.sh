#!/usr/bin/env bash
# The CUDA part of the test suite and the GPU benchmarks, for a machine with an NVIDIA GPU.
# Run from the project root with warp-lang importable (e.g. PYTHONPATH set by the caller);
# results go to ${OUT:-gpu_out}/. Usage: scripts/gpu_suite.sh [tests|bench|ros|all]
set -uo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
out="${OUT:-gpu_out}"; mkdir -p "$out"
what="${1:-all}"
py="${PYTHON:-python3}"
run() { echo "+ $*"; "$@"; }
if [[ "$what" == tests || "$what" == all ]]; then
  run $py -m pytest -q -p no:cacheprovider test/test_solver_oracle.py test/test_solver_physics.py \
    test/test_solver_degenerate.py test/test_fracture.py test/test_interactions.py 2>&1 | tail -40 | tee "$out/pytest_cuda.txt"
fi
if [[ "$what" == bench || "$what" == all ]]; then
  for scene in broken_heart twisting_bar_fracture fracturing_ball bar; do
    run $py -m csm_ros.bench.cli speed --scene "$scene" --device cuda:0 --steps 600 --warmup 20 --profile \
      --json "$out/speed_${scene}_cuda.json" 2>&1 | grep -v '^Module' | tee "$out/speed_${scene}_cuda.txt"
  done
  run $py -m csm_ros.bench.cli compare --scene broken_heart --json "$out/compare_heart.json" 2>&1 | grep -v '^Module' | tee "$out/compare_heart.txt"
  run $py -m csm_ros.bench.cli scale --device cuda:0 --json "$out/scale_cuda.json" 2>&1 | grep -v '^Module' | tee "$out/scale_cuda.txt"
  run $py -m csm_ros.bench.cli pruning --scene bar --device cuda:0 --json "$out/pruning_cuda.json" 2>&1 | grep -v '^Module' | tee "$out/pruning_cuda.txt"
fi
if [[ "$what" == ros || "$what" == all ]]; then
  run $py -m pytest -q -p no:cacheprovider test/ros/test_ros_node.py test/ros/test_ros_staging.py 2>&1 | tail -30 | tee "$out/pytest_ros_cuda.txt"
  run $py -m csm_ros.bench.cli node --scene broken_heart --device cuda:0 --seconds 10 --json "$out/node_cuda.json" 2>&1 | grep -v '^Module' | tee "$out/node_cuda.txt"
fi
