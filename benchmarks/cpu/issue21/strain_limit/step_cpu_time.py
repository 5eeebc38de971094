"""Per-step CPU time of csm_ros on one scene (issue 21): a shared core's time slices taken by
other processes do not count, as they do in wall time.

usage: PYTHONPATH=CHECKOUT python step_cpu_time.py SCENE STEPS SKIP
SCENE as `csm_bench speed --scene` takes it (bundled name, file or ref:NAME); the CPU device, one
thread per step on the calling thread (run it under ``taskset -c CORE``). Prints one JSON line:
mean, median, p95 and max of the CPU time [ms] of steps SKIP..STEPS-1, and the final counts.
"""
import json
import sys
import time

import numpy as np
import warp as wp

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation

wp.config.quiet = True
name, steps, skip = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu")
ms = []
for _ in range(steps):
    t0 = time.thread_time()
    sim.step()
    wp.synchronize()
    ms.append(1e3 * (time.thread_time() - t0))
w = np.array(ms[skip:])
print(json.dumps({"scene": name, "steps": [skip, steps - 1], "mean_ms": round(float(w.mean()), 4),
                  "median_ms": round(float(np.median(w)), 4), "p95_ms": round(float(np.percentile(w, 95)), 4),
                  "max_ms": round(float(w.max()), 4), "particles": sim.particle_count, "clusters": sim.cluster_count}))
