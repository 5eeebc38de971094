"""Thread CPU time of single kernels of a scene's step, launched again and again on the same
inputs: the scene stepped WARMUP steps, one profiled (eager) step records the arguments of
the first launch of each named kernel, then each is launched REPEATS times (default 30) and
its median and minimum printed. A kernel that writes what it reads (a contact pass's outputs
are not its inputs) measures the same work every launch. One host thread: run under taskset.
usage: python kernel_repeat.py SCENE WARMUP KERNEL[,KERNEL...] [REPEATS]"""
import sys
import time

import numpy as np

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.step import host_threads

scene_name, warm, names = sys.argv[1], int(sys.argv[2]), sys.argv[3].split(",")
repeats = int(sys.argv[4]) if len(sys.argv) > 4 else 30
scene, _ = load_bench_scene(scene_name)
sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
for _ in range(warm):
    sim.step()
recorded = {}
launch = host_threads.launch


def spy(kernel, *a, **k):
    name = kernel.key.split(".")[-1]
    if name in names and name not in recorded:
        recorded[name] = (kernel, a, dict(k))
    return launch(kernel, *a, **k)


host_threads.launch = spy
sim.step(profile=True)
host_threads.launch = launch
for name in names:
    kernel, a, k = recorded[name]
    ms = []
    for _ in range(repeats):
        t = time.thread_time()
        launch(kernel, *a, **k)
        ms.append(1e3 * (time.thread_time() - t))
    print(f"{scene_name} step {warm}: {name} median {np.median(ms):.3f} min {np.min(ms):.3f} ms ({repeats} launches)")
