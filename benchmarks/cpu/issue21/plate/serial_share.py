"""Thread CPU time per kernel of eager steps on one thread, split into what a threaded step can
split and what runs alone (on part 0, while the other host threads wait at a barrier).

    python serial_share.py SCENE WARMUP STEPS [THREADS]

Builds SCENE on the CPU with ``solver.cpu_threads`` = 1, runs WARMUP steps, then STEPS profiled
eager steps (``sim.step(profile=True)``: every launch runs on the calling thread), timing each
kernel launch with ``time.thread_time``. A launch through `host_threads.launch` counts as
*split* when its kernel has a splittable row variant and its rows give at least two parts
(``rows // min_rows() >= 2``; a threaded step splits it then), else *alone*; every other
``wp.launch`` (scans, one-thread kernels) counts as alone. THREADS (default 16) is what
`host_threads.split_parts` answers from the start, so passes that choose a method by the
thread count (the CPU scans) take the one a THREADS-thread step records; they still run on
this thread. "other" is the rest of the step (Python, memsets, copies). Prints ms per step:
step, split, alone, other, then the alone kernels, largest first.
"""

import collections
import sys
import time

import warp as wp

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.step import host_threads

name, warm, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
threads = int(sys.argv[4]) if len(sys.argv) > 4 else 16
if hasattr(host_threads, "split_parts"):  # (before the warm-up: the split kernels are built there)
    host_threads.split_parts = lambda: threads
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
for _ in range(warm):
    sim.step()
tot = collections.defaultdict(float)
kind = {}
on = [False]
orig_launch, orig_wl = host_threads.launch, wp.launch


def timed_launch(kernel, dim, **kw):
    if not on[0]:
        return orig_launch(kernel, dim, **kw)
    on[0] = False
    rk = host_threads.row_kernel(kernel)
    n = int(dim[0] if isinstance(dim, (list, tuple)) else dim)
    split = rk is not None and rk.splittable and n // rk.min_rows() >= 2
    t = time.thread_time()
    try:
        return orig_launch(kernel, dim, **kw)
    finally:
        nm = kernel.key.split(".")[-1]
        tot[nm] += time.thread_time() - t
        kind[nm] = "split" if split else "alone"
        on[0] = True


def timed_wp_launch(kernel, *a, **kw):
    if not on[0]:
        return orig_wl(kernel, *a, **kw)
    on[0] = False
    t = time.thread_time()
    try:
        return orig_wl(kernel, *a, **kw)
    finally:
        nm = "wp:" + getattr(kernel, "key", "?").split(".")[-1]
        tot[nm] += time.thread_time() - t
        kind[nm] = "alone"
        on[0] = True


host_threads.launch = timed_launch
wp.launch = timed_wp_launch
all_t = 0.0
for _ in range(steps):
    on[0] = True
    t = time.thread_time()
    sim.step(profile=True)
    all_t += time.thread_time() - t
    on[0] = False
s = collections.defaultdict(float)
for k, v in tot.items():
    s[kind[k]] += v
print(f"{name}: step {1e3 * all_t / steps:.2f} ms; split {1e3 * s['split'] / steps:.2f}; "
      f"alone {1e3 * s['alone'] / steps:.2f}; other {1e3 * (all_t - sum(s.values())) / steps:.2f}")
for k, v in sorted(tot.items(), key=lambda kv: -kv[1])[:50]:
    if kind[k] == "alone":
        print(f"  alone {k:32s} {1e3 * v / steps:7.3f} ms/step")
