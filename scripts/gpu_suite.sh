#!/usr/bin/env bash
# The CUDA part of the test suite and the GPU benchmarks, for a machine with an NVIDIA GPU.
# Run from the project root with warp-lang (and for `ros`, rclpy) importable, e.g. after
# `source .gpuw/C/unpack.sh` (scripts/gpu_stage.sh). Results go to ${RESULTS:-gpu_out}/; when
# $OUT is set, they are also packed into $OUT/gpu_results.tgz after every stage, so a run cut
# short still returns what it finished. Stages run most important first, each under a timeout.
# Usage: scripts/gpu_suite.sh [tests|verify|measure|blocks|hostcores|speeds|gpusteps|closing|kernelcache|final|cores|robots|bench|ros|fracture|precision|node|step|launches|issue21|sweep|all]
#   measure: a session's first call (colliders, GPU steps, a block sweep, CUDA cases).
#   blocks: the GPU steps at BLOCK (256) threads a cluster block against 128.
#   hostcores: 16 and 4 host threads and the node at 60 Hz.
#   verify: after merges, the colliders' device activities, the CUDA cases of the latest changes and
#   the kernel times. speeds: then the GPU step of every fracture scene and the bar, and the host's
#   threads (1, 4, 16) on the heart and the plate, 4 on the growing scenes. gpusteps: the GPU
#   steps of `speeds` alone. closing: a session's last call (colliders, GPU steps, 16 and 4
#   host threads, the CUDA cases of the latest changes), most important first. kernelcache:
#   this machine's Warp kernel cache into $OUT (see scripts/gpu_stage.sh).
#   final: after `tests`, one call: 16 colliders, the fracture scenes and the bar synchronised and
#   free-running, the node for 60 s. cores: the host threads (`scripts/thread_probe.py` at 1,
#   2, 4, 8 and 16) and every bundled scene on 1 and 4 threads.
#   robots: 16 colliders' share of the step (issue 22), the depth camera (issue 23), the host's
#   CPU threads at 1, 4 and 16 (issue 21).
#   launches: the GPU step at its launch count (issue 21, item 4), no tests: every fracture
#   scene and the elastic bar synchronised and free-running (600 steps after 20; with BASE,
#   the baseline too), the device operations per step counted on CUDA (`csm_bench launches`,
#   as on the CPU), the bar with one strain-limiting iteration, the kernel times. At most 9
#   minutes (a cold kernel cache: about 5). issue21: the same with the node (broken heart at
#   real time for 60 s, and the baseline's) after the speeds, for one call. sweep: the
#   cluster kernels at 32-256 threads a block.
#   step: the host-free step (issue 21, item 4): the CUDA tests of the one-pass scan, the step
#   mirror, growth ahead of need, the device-packed cloud, graph replay and the device topology
#   change; every fracture scene and the elastic bar synchronised and free-running (600 steps
#   after 20). At most 9 minutes (about 5). `node` then gives the stream (item 5): the node at
#   real time for 60 s and the publish path of broken_heart, at most 5 minutes.
#   precision: the CUDA tests of both solver.precision builds, float32 against float64 step costs.
#   fracture: the device topology change's CUDA tests and the fracture scenes' step costs
#   (600 steps each, fracture included), the quickest check of the fracture work.
set -uo pipefail
cd "$(dirname "$0")/.."
source scripts/env.sh
res="${RESULTS:-gpu_out}"; mkdir -p "$res"; res="$(cd "$res" && pwd)"
what="${1:-all}"
py="${PYTHON:-python3}"
t0=$(date +%s)
stage() { echo "[t+$(( $(date +%s) - t0 ))s] $*"; }
save() { [ -n "${OUT:-}" ] && tar czf "$OUT/gpu_results.tgz" -C "$res" . 2>/dev/null; return 0; }
bench() {  # bench NAME TIMEOUT ARGS...: csm_bench ARGS, text to NAME.txt, JSON to NAME.json
  local name="$1" limit="$2"; shift 2
  echo "+ csm_bench $*"
  timeout "$limit" $py -m csm_ros.bench.cli "$@" --json "$res/$name.json" 2>&1 | grep -v '^Module' | tee "$res/$name.txt"
  save
}
# With BASE=DIR (a baseline's csm_ros/ and scripts/, e.g. another commit's `git archive`),
# `both` runs a benchmark with this tree and then with the baseline (NAME_base), on the same
# machine in the same call, so the two compare.
both() {
  local name="$1" limit="$2"; shift 2
  bench "$name" "$limit" "$@"
  if [ -n "${BASE:-}" ]; then
    echo "+ (baseline $BASE) csm_bench $*"
    (cd "$BASE" && PYTHONPATH="${PYTHONPATH//$PWD/$BASE}" timeout "$limit" $py -m csm_ros.bench.cli "$@" \
      --json "$res/${name}_base.json" 2>&1 | grep -v '^Module' | tee "$res/${name}_base.txt")
    save
  fi
}
gpu_steps() {  # gpu_steps RUN LIMIT STEPS: RUN (bench or both) the synchronised and free-running
  # GPU step of every fracture scene and the elastic bar
  local run="$1" limit="$2" steps="$3" scene
  for scene in broken_heart twisting_bar_fracture fracturing_ball bar; do
    $run "step_${scene}_cuda" "$limit" speed --scene "$scene" --device cuda:0 --steps "$steps" --warmup 20 --free-running
  done
}
cuda_tests() {  # cuda_tests NAME TIMEOUT FILES...: the `cuda` cases of FILES, summary to NAME.txt
  local name="$1" limit="$2"; shift 2
  timeout "$limit" $py -m pytest -q -p no:cacheprovider -k cuda -rfs "$@" 2>&1 | grep -v '^Module' | tail -30 \
    | tee "$res/$name.txt"
  save
}
nvidia-smi -L 2>/dev/null | tee "$res/device.txt"
git log -1 --format='commit %h %cI' 2>/dev/null | tee -a "$res/device.txt"
if [[ "$what" == fracture ]]; then
  stage "CUDA fracture tests"
  cuda_tests pytest_fracture_cuda 300 test/test_fracture_device.py test/test_fracture.py \
    test/test_contact_conservation.py test/test_solver_graph.py
  stage "fracture scenes"
  for scene in broken_heart twisting_bar_fracture fracturing_ball; do
    bench "speed_${scene}_cuda" 120 speed --scene "$scene" --device cuda:0 --steps 600 --warmup 20
  done
  stage "kernel times"
  timeout 100 $py scripts/gpu_kernel_times.py --device cuda:0 broken_heart:75 twisting_bar_fracture:260 \
    2>&1 | grep -v '^Module' | tee "$res/kernel_times.txt"
  save
fi
if [[ "$what" == precision ]]; then
  stage "CUDA tests in both precisions"
  cuda_tests pytest_precision_cuda 300 test/test_solver_oracle.py test/test_fracture_device.py test/test_fracture.py \
    test/test_solver_graph.py
  stage "speed, float32 against float64"
  for scene in broken_heart twisting_bar_fracture bar; do
    bench "precision_${scene}_cuda" 150 precision --scene "$scene" --device cuda:0 --steps 600 --warmup 20
  done
  stage "conformance (needs ../shared/reference: skipped without it)"
  bench conformance_cuda 200 conformance --device cuda:0 --run brokenHeart --frames 120 --precision float32 --precision float64
fi
if [[ "$what" == step ]]; then
  stage "CUDA tests of the host-free step and the device-packed cloud"
  cuda_tests pytest_step_cuda 240 test/test_scan.py test/test_step_mirror.py test/test_growth_ahead.py \
    test/ros/test_ros_staging.py test/test_solver_graph.py test/test_fracture_device.py test/test_launch_count.py
  stage "speed, synchronised and free-running"
  gpu_steps bench 75 600
fi
if [[ "$what" == launches || "$what" == issue21 ]]; then
  stage "speed, synchronised and free-running"
  gpu_steps both 150 600
fi
if [[ "$what" == issue21 ]]; then
  stage "node, broken heart at real time for 60 s"
  both node_broken_heart_cuda_60s 150 node --scene broken_heart --device cuda:0 --seconds 60
fi
if [[ "$what" == launches || "$what" == issue21 ]]; then
  stage "device operations per step, counted on CUDA"
  for scene in bar broken_heart; do
    bench "launches_${scene}_cuda" 60 launches --scene "$scene" --device cuda:0
  done
  stage "one strain-limiting iteration against eight (the bar)"
  bench step_bar_iterations1_cuda 45 speed --scene bar --device cuda:0 --steps 600 --warmup 20 --free-running \
    --set solver.constraint_iterations=1
  stage "kernel times"
  timeout 100 $py scripts/gpu_kernel_times.py --device cuda:0 2>&1 | grep -v '^Module' | tee "$res/kernel_times.txt"
  save
fi
if [[ "$what" == sweep ]]; then
  stage "cluster block sweep"
  for b in 32 64 128 256; do
    for scene in broken_heart bar; do
      bench "speed_${scene}_cuda_block$b" 45 speed --scene "$scene" --device cuda:0 --steps 300 --warmup 20 --cluster-block "$b"
    done
  done
fi
if [[ "$what" == node ]]; then
  stage "node, broken heart at real time for 60 s"
  both node_broken_heart_cuda_60s 150 node --scene broken_heart --device cuda:0 --seconds 60
  stage "publish path (device-packed cloud against the per-field path)"
  bench publish_broken_heart_cuda 90 pruning --scene broken_heart --device cuda:0
  bench speed_bar_cuda 60 speed --scene bar --device cuda:0 --steps 600 --warmup 20
fi
if [[ "$what" == final ]]; then
  # one call of at most ~7 minutes after `tests`: what the open issues still need measured
  stage "16 colliders (issue 22)"
  bench colliders_cuda 60 colliders --device cuda:0 --count 16 --steps 200
  stage "steps, synchronised and free-running (issue 21)"
  gpu_steps bench 50 400
  stage "node, broken heart at real time for 60 s (issue 21, the stream)"
  bench node_broken_heart_cuda_60s 100 node --scene broken_heart --device cuda:0 --seconds 60
fi
if [[ "$what" == verify ]]; then
  # after merges, one short call: the colliders' device activities (issue 22), then the CUDA
  # cases of the code changed since the last `tests`
  stage "16 colliders (issue 22), with the device activities"
  bench colliders_cuda 90 colliders --device cuda:0 --count 16 --steps 200
  stage "CUDA tests of the latest changes"
  xd=""; $py -c "import xdist" 2>/dev/null && xd="-n 6"
  files=""
  for f in test/test_host_mapped.py test/test_colliders.py test/test_step_mirror.py test/test_fracture_device.py \
      test/test_solver_graph.py test/test_growth_ahead.py test/test_reference_collision.py test/test_fracture.py \
      test/test_scan.py test/test_launch_count.py test/test_contacts.py test/test_particle_grid.py; do
    [ -f "$f" ] && files="$files $f"; done
  timeout ${TESTS_LIMIT:-200} $py -m pytest -q -p no:cacheprovider $xd -k cuda -rfE $files \
    2>&1 | grep -v '^Module' | tail -25 | tee "$res/pytest_verify_cuda.txt"
  save
  stage "kernel times (where the GPU step goes)"
  timeout 100 $py scripts/gpu_kernel_times.py --device cuda:0 2>&1 | grep -v '^Module' | tee "$res/kernel_times.txt"
  save
fi
if [[ "$what" == speeds || "$what" == gpusteps ]]; then
  # one call after `verify`: the GPU step (issue 21) and (speeds) the host's cores on the heavy scenes
  stage "steps, synchronised and free-running (with BASE, the baseline's after each)"
  gpu_steps both 60 400
fi
if [[ "$what" == kernelcache ]]; then
  # Warp's kernel cache of this machine into $OUT/wcache.tar.xz (a few MB): carried as
  # .gpucache/ and unpacked into ~/.cache/warp before the suite, a fresh machine's later call
  # compiles only the modules changed since
  [ -n "${OUT:-}" ] && tar cf - -C "$HOME/.cache/warp" . | xz -T0 -6 > "$OUT/wcache.tar.xz" && ls -la "$OUT/wcache.tar.xz"
fi
if [[ "$what" == closing ]]; then
  # a session's last call, most important first: 16 colliders (issue 22), the GPU steps, the
  # CUDA cases of the session's changes, the host's 16 threads on the heart and the plate, 4
  # threads on the growing scenes (issue 21)
  stage "16 colliders (issue 22)"
  bench colliders_cuda 90 colliders --device cuda:0 --count 16 --steps 200
  stage "steps, synchronised and free-running"
  gpu_steps bench 60 400
  stage "CUDA tests of the latest changes"
  xd=""; $py -c "import xdist" 2>/dev/null && xd="-n 4"
  timeout ${TESTS_LIMIT:-90} $py -m pytest -q -p no:cacheprovider $xd -k cuda -rfE test/test_recovery.py \
    test/test_host_mapped.py test/test_step_mirror.py 2>&1 | grep -v '^Module' | tail -12 | tee "$res/pytest_closing_cuda.txt"
  save
  stage "host threads: 1 and 16 on the heart and the plate"
  bench threads_16_cpu 120 threads --scenes broken_heart,projectile_plate_brittle --threads 1,16 --steps 100 --warmup 20
  stage "host threads: 1 and 4 on the growing scenes (real time: max step <= 16.7 ms)"
  bench threads_4_growth_cpu 100 threads --scenes fracturing_ball,twisting_bar_fracture --threads 1,4 --steps 300 --warmup 20
fi
if [[ "$what" == measure ]]; then
  # a session's first call: 16 colliders (issue 22), then the GPU steps at 128, 512 and 256
  # threads a cluster block (alternating scenes, so a call cut short still compares), the CUDA
  # cases of the latest changes, the kernel times at 128 and 512
  stage "16 colliders (issue 22)"
  bench colliders_cuda 90 colliders --device cuda:0 --count 16 --steps 200
  stage "steps, synchronised and free-running, at 128 / 512 / 256 threads a cluster block"
  # (a scene's first run compiles its CUDA modules: up to ~170 s for the heart without a cache)
  for scene in bar broken_heart fracturing_ball twisting_bar_fracture; do
    for b in 128 512 256; do
      bench "step_${scene}_cuda_block$b" 200 speed --scene "$scene" --device cuda:0 --steps 400 --warmup 20 \
        --free-running --cluster-block "$b"
    done
  done
  stage "CUDA tests of the latest changes"
  xd=""; $py -c "import xdist" 2>/dev/null && xd="-n 4"
  timeout ${TESTS_LIMIT:-120} $py -m pytest -q -p no:cacheprovider $xd -k cuda -rfE test/test_recovery.py \
    test/test_host_mapped.py test/test_step_mirror.py test/test_colliders.py 2>&1 | grep -v '^Module' | tail -12 \
    | tee "$res/pytest_measure_cuda.txt"
  save
  stage "kernel times at 128 and 512 threads a block (bar, heart)"
  for b in 128 512; do
    timeout 60 $py scripts/gpu_kernel_times.py --device cuda:0 --cluster-block $b bar:20 broken_heart:60 2>&1 \
      | grep -v '^Module' | tee "$res/kernel_times_block$b.txt"
  done
  save
fi
if [[ "$what" == blocks ]]; then
  # the cluster kernels at ${BLOCK:-256} threads a block against 128 (reductions.CLUSTER_BLOCK),
  # scene by scene in the order BLOCK, 128, BLOCK (the first run of a scene also compiles and a
  # call's first runs read slower: the seventh session's pairs, each in one order, disagreed);
  # the kernel cache saved after the first scene
  blk="${BLOCK:-256}"
  for scene in broken_heart fracturing_ball twisting_bar_fracture bar; do
    stage "$scene at $blk, 128 and $blk threads a cluster block"
    for b in "$blk" 128 "$blk"; do
      tag="block$b"; [ -f "$res/step_${scene}_cuda_$tag.json" ] && tag="${tag}_again"
      bench "step_${scene}_cuda_$tag" 200 speed --scene "$scene" --device cuda:0 --steps 400 --warmup 20 \
        --free-running --cluster-block "$b"
    done
    [ "$scene" = broken_heart ] && [ -n "${OUT:-}" ] && tar cf - -C "$HOME/.cache/warp" . | xz -T0 -6 > "$OUT/wcache.tar.xz"
  done
fi
if [[ "$what" == hostcores ]]; then
  # the host's CPU threads (issue 21) with room for a cold CPU kernel compile, then the node
  stage "host threads: 1 and 16 on the heart and the plate"
  bench threads_16_cpu 330 threads --scenes broken_heart,projectile_plate_brittle --threads 1,16 --steps 100 --warmup 20
  stage "host threads: 1 and 4 on the growing scenes (real time: max step <= 16.7 ms)"
  bench threads_4_growth_cpu 150 threads --scenes fracturing_ball,twisting_bar_fracture --threads 1,4 --steps 300 --warmup 20
  stage "node, broken heart at real time for 60 s"
  bench node_broken_heart_cuda_60s 110 node --scene broken_heart --device cuda:0 --seconds 60
fi
if [[ "$what" == speeds ]]; then
  stage "host threads: 1, 4 and 16 on the heart and the plate; 4 on the growing scenes"
  bench threads_16_cpu 150 threads --scenes broken_heart,projectile_plate_brittle --threads 1,4,16 --steps 100 --warmup 20
  bench threads_4_growth_cpu 120 threads --scenes fracturing_ball,twisting_bar_fracture --threads 1,4 --steps 300 --warmup 20
fi
if [[ "$what" == cores ]]; then
  # the host's CPU cores (issue 21): scaling to 16 threads, and every bundled scene on 4
  stage "host threads of this CPU (captures, then steps)"
  timeout 200 $py scripts/thread_probe.py --threads 1,2,4,8,16 --spins 2048 --steps 80 --warmup 60 2>&1 \
    | grep -v '^Module' | tee "$res/thread_probe.txt"
  save
  stage "every bundled scene on 1 and 4 threads (real time at 60 Hz: max step <= 16.7 ms)"
  bench threads_4_cpu 300 threads --threads 1,4 --steps 300 --warmup 60
fi
if [[ "$what" == tests || "$what" == all ]]; then
  stage "CUDA tests (the GPU code of the latest work first; -v streamed, so a timeout keeps what ran)"
  xd=""; $py -c "import xdist" 2>/dev/null && xd="-n 6"
  timeout ${TESTS_LIMIT:-330} $py -m pytest -v -p no:cacheprovider $xd -k cuda -rfE test/test_reference_collision.py \
    test/test_strain_limit_kernels.py \
    test/test_colliders.py test/test_solver_graph.py test/test_contacts.py test/test_particle_grid.py test/test_scan.py \
    test/test_fragments.py test/test_contact_conservation.py test/test_reference_conformance.py test/test_substep_stages.py \
    test/test_launch_count.py \
    test/test_solver_oracle.py test/test_step_mirror.py test/test_recovery.py test/test_sensors.py test/test_interactions.py \
    test/test_fracture_device.py test/test_solver_physics.py test/test_fracture.py test/test_growth_ahead.py \
    test/ros/test_ros_staging.py test/ros/test_ros_perception.py test/test_precision.py test/test_solver_degenerate.py \
    2>&1 | grep -v '^Module' > "$res/pytest_cuda.log"
  grep -E "FAILED|ERROR" "$res/pytest_cuda.log" | head -30; tail -5 "$res/pytest_cuda.log" | tee "$res/pytest_cuda.txt"
  save
fi
if [[ "$what" == robots || "$what" == all ]]; then
  stage "16 colliders, the depth camera, the CPU threads of this host"
  bench colliders_cuda 60 colliders --device cuda:0 --count 16 --steps 300
  bench sensors_heart_cuda 60 sensors --scene broken_heart --device cuda:0 --rounds 4
  bench threads_cpu 120 threads --scenes broken_heart,projectile_plate_brittle --threads 1,4,16 --steps 100 --warmup 60
fi
if [[ "$what" == bench || "$what" == all ]]; then
  stage "kernel times"
  timeout 120 $py scripts/gpu_kernel_times.py --device cuda:0 2>&1 | grep -v '^Module' | tee "$res/kernel_times.txt"
  save
  stage "speed"
  for scene in broken_heart twisting_bar_fracture fracturing_ball bar; do
    bench "speed_${scene}_cuda" 90 speed --scene "$scene" --device cuda:0 --steps 600 --warmup 20 --profile
  done
  stage "cluster block sweep"
  for b in 32 64 256; do
    bench "speed_broken_heart_cuda_block$b" 60 speed --scene broken_heart --device cuda:0 --steps 300 --warmup 20 --cluster-block "$b"
  done
  stage "capture-after sweep"
  for n in 0 1 4; do
    for scene in broken_heart twisting_bar_fracture; do
      bench "speed_${scene}_cuda_capture$n" 60 speed --scene "$scene" --device cuda:0 --steps 300 --warmup 20 --capture-after "$n"
    done
  done
  stage "compare, graph"
  bench compare_broken_heart 90 compare --scene broken_heart
  bench graph_broken_heart_cuda 60 graph --scene broken_heart --device cuda:0 --steps 300
  stage "scale"
  bench scale_cuda 240 scale --device cuda:0 --steps 100 --budget-s 3 --plot "$res/scale_cuda.png"
  stage "pruning"
  bench pruning_bar_cuda 60 pruning --scene bar --device cuda:0
fi
if [[ "$what" == ros || "$what" == all ]]; then
  stage "ROS on CUDA"
  # (the node tests first build every CPU kernel module, test/ros/conftest.py: seconds with the
  # carried cache; without it 5.4 min of compilation on one core of the 2-core EPYC, spread over every core)
  timeout 180 $py -m pytest -q -p no:cacheprovider -k cuda -rfs test/ros/test_ros_node.py 2>&1 | tail -15 \
    | tee "$res/pytest_ros_cuda.txt"
  save
  bench node_broken_heart_cuda 60 node --scene broken_heart --device cuda:0 --seconds 8
fi
stage "done"
