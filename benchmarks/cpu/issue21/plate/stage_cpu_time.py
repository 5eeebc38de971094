"""CPU time of the collision stage alone (one substep, eager: kernel by kernel, Python launch
overhead included) on a fixed state: the scene stepped WARMUP steps, then the stage run REPS
times, each from the same positions and velocities; thread CPU time (`time.thread_time`), min
and median. usage: python stage_cpu_time.py SCENE WARMUP REPS"""
import sys
import time

import numpy as np
import warp as wp

from csm_ros.bench.provenance import git_commit
from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation

name, warm, reps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu")
for _ in range(warm):
    sim.step()
stage, state = sim.solver.collisions, sim.state
x0, v0 = wp.clone(state.particle_q), wp.clone(state.particle_qd)
h = sim.params.solver_dt / sim.params.solver_substeps
ms = []
for _ in range(reps + 3):  # (the first three: warm caches)
    wp.copy(state.particle_q, x0)
    wp.copy(state.particle_qd, v0)
    t = time.thread_time()
    try:
        stage.run(sim.solver, state)  # (h from the step row: after 4de0fe4)
    except TypeError:
        stage.run(sim.solver, state, h)  # (the stage's signature up to 4de0fe4)
    ms.append(1e3 * (time.thread_time() - t))
ms = np.asarray(ms[3:])
n = sim.particle_count
print(f"{name} commit {git_commit()['commit'][:7]} step {warm}: collision stage min {ms.min():.3f} median "
      f"{np.median(ms):.3f} ms; {n} particles, {int(stage.particle_near.numpy()[:n].sum())} taking part")
