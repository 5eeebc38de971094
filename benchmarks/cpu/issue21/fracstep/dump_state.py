"""Step a scene on the CPU and save its final live state (every capacity-sized topology and
state array cut at the live counts) for a bit-for-bit comparison of two checkouts
(`same_state.py`). usage: python dump_state.py SCENE STEPS THREADS OUT.npz [key=value ...]"""
import sys

import numpy as np
import warp as wp

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation

name, steps, threads, out = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4]
over = {"solver.cpu_threads": threads} | dict(kv.split("=", 1) for kv in sys.argv[5:])
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu", over)
events = sum(len(sim.step().fractures or []) for _ in range(steps))
st, topo = sim.state, sim.state.topology
N, C, K = sim.solver.model.capacities
act = topo.active.numpy()
n, c, k = (int(v) for v in act[:3])
cut = {N: n, N + 1: n + 1, C: c, C + 1: c + 1, K: k}
assert len(cut) == 5, "capacities too alike to tell the arrays apart"
arrays = {"active": act}
for owner, obj in (("topo", topo), ("state", st)):
    for a, v in vars(obj).items():
        if isinstance(v, wp.array) and v.ndim >= 1 and v.shape[0] in cut:
            arrays[f"{owner}.{a}"] = v.numpy()[: cut[v.shape[0]]]
np.savez(out, **arrays)
print(name, "steps", steps, "threads", threads, "live", (n, c, k), "events", events, "arrays", len(arrays))
