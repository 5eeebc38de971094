"""The final state of a bundled or reference scene on the CPU after STEPS steps with
`solver.cpu_threads` THREADS: every array of the state and its topology, to OUT.npz (for
`same_state.py`). usage: python final_state.py SCENE STEPS THREADS OUT.npz"""
import sys, numpy as np, warp as wp
wp.config.quiet = True
from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
name, steps, threads, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
scene, _ = load_bench_scene(name)
kw = {}
sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": threads})
for _ in range(steps):
    sim.step()
d = {}
for obj, pre in ((sim.state, "s."), (sim.state.topology, "t.")):
    for k, v in vars(obj).items():
        if isinstance(v, wp.array):
            d[pre + k] = v.numpy()
np.savez(out, **d)
print(name, "threads", sim.params.solver_cpu_threads, "particles", sim.particle_count, "arrays", len(d))
