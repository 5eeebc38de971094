"""Where twisting_bar_fracture's broken steps go: every 20 steps on one CPU thread, the step's
wall time, the live particles and clusters, the fragments, the particles the broad phase
flagged near another piece and those with a contact weight.

    python shatter_probe.py STEPS        (run under ``taskset -c 1``)
"""
import sys
import time

import numpy as np

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.kernels.active import CLUSTERS, PARTICLES

scene, _ = load_bench_scene("twisting_bar_fracture")
sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
contacts = sim.solver.collisions
steps = int(sys.argv[1])
for i in range(steps):
    t = time.perf_counter()
    sim.step()
    dt = time.perf_counter() - t
    if i % 20 == 0 or i > steps - 3:
        live = sim.state.topology.active.numpy()
        n = live[PARTICLES]
        print(i, f"{dt * 1e3:.2f} ms", "particles", n, "clusters", live[CLUSTERS],
              "fragments", np.unique(sim.state.particle_fragment.numpy()[:n]).size,
              "flagged", int(contacts.particle_near.numpy()[:n].sum()),
              "contact weight > 0", int((contacts.contact_weight.numpy()[:n] > 0).sum()), flush=True)
