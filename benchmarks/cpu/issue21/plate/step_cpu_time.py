"""Per-step times of a bundled scene on the CPU, wall clock and the calling thread's CPU time.

On a shared machine another process's time slices land in the wall clock of a step; a step of
one host thread (`solver.cpu_threads` 1: run under ``taskset -c 1``) runs wholly on the calling
thread, so its thread CPU time (`time.thread_time`) leaves them out (not the cache misses they
cause). ``--settle``: the Python heap settled after the warm-up (`runner.heap.settle`, as
csm_bench and the node do), so that no full garbage collection (50-100 ms) lands in a timed step.
usage: python step_cpu_time.py SCENE WARMUP STEPS OUT.json [--settle]"""
import json
import sys
import time

import numpy as np

from csm_ros.bench.provenance import run_header
from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation


def stats(ms):
    a = np.asarray(ms)
    return {"mean_ms": float(a.mean()), "median_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)),
            "max_ms": float(a.max())}


name, warm, steps, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
settle = "--settle" in sys.argv[5:]
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu")
for _ in range(warm):
    sim.step()
if settle:
    from csm_ros.runner import heap

    heap.settle()
wall, cpu, kinds = [], [], []
for _ in range(steps):
    t, c = time.perf_counter(), time.thread_time()
    r = sim.step()
    cpu.append(1e3 * (time.thread_time() - c))
    wall.append(1e3 * (time.perf_counter() - t))
    kinds.append(r.launch + ("+fracture" if r.fractures else ""))
by_kind = {k: stats([c for c, kk in zip(cpu, kinds) if kk == k]) | {"steps": kinds.count(k)} for k in sorted(set(kinds))}
result = {"scene": name, "warmup": warm, "steps": steps, "particles": sim.particle_count, "clusters": sim.cluster_count,
          "wall": stats(wall), "cpu": stats(cpu), "cpu_by_kind": by_kind, "cpu_ms": cpu, "kinds": kinds}
head = run_header(sys.argv[1:], ["cpu"])
head["command"] = "python step_cpu_time.py " + " ".join(sys.argv[1:])
json.dump({"header": head, "result": result}, open(out, "w"))
c = result["cpu"]
print(f"{name}: cpu mean {c['mean_ms']:.2f} median {c['median_ms']:.2f} p99 {c['p99_ms']:.2f} max {c['max_ms']:.2f} "
      f"(max/median {c['max_ms'] / c['median_ms']:.1f}); wall mean {result['wall']['mean_ms']:.2f}")
