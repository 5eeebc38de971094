"""The bit-identity check: sha1 (first 12 hex digits) of the live particles' positions and
velocities after STEPS steps of a bundled scene on the CPU at one host thread.
usage: python state_hash.py SCENE@STEPS ..."""
import hashlib
import sys

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation

for arg in sys.argv[1:]:
    name, steps = arg.rsplit("@", 1)
    scene, _ = load_bench_scene(name)
    sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
    for _ in range(int(steps)):
        sim.step()
    n = sim.particle_count
    digest = hashlib.sha1(sim.state.particle_q.numpy()[:n].tobytes() + sim.state.particle_qd.numpy()[:n].tobytes())
    print(name, steps, n, sim.cluster_count, digest.hexdigest()[:12], flush=True)
