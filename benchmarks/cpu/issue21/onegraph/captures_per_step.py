"""Which steps of a run capture the step graph, and why: every step that did not replay the graph
(or after which the buffers grew) with its wall time, the capacities, live counts and the host
threads the step uses; at the end the peak live particle count.
usage: python captures_per_step.py SCENE CPU_THREADS STEPS [CPU_PARTICLE_HEADROOM]"""
import sys
import time

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.data import model as model_mod

name, threads, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
if len(sys.argv) > 4:
    model_mod.CPU_PARTICLE_HEADROOM = float(sys.argv[4])
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": threads})
m = sim.solver.model
print(f"{name} threads {threads} start caps {m.capacities} live {sim.particle_count} {sim.cluster_count} "
      f"used {sim.solver.cpu_threads_for()}")
prev, peak = m.capacities, 0
for k in range(steps):
    t = time.perf_counter()
    r = sim.step()
    ms = 1e3 * (time.perf_counter() - t)
    m = sim.solver.model
    peak = max(peak, sim.particle_count)
    if r.launch != "graph" or m.capacities != prev:
        print(f"step {k:4d} {r.launch:8s} {ms:8.1f} ms caps {m.capacities} live {sim.particle_count} "
              f"{sim.cluster_count} used {sim.solver.cpu_threads_for()}")
        prev = m.capacities
print(f"{name} peak live particles {peak} = {peak / m.initial_counts[0]:.3f} x initial; caps at end {m.capacities}")
