"""Python's full (generation-2) collections during stepping: broken_heart at 1 and 2 threads, 20
warm-up steps each, then 600 steps each in turn; prints the collections by generation, the
full ones' durations and the slowest step. usage: python gc_pause.py plain|freeze (freeze:
gc.collect() and gc.freeze() after the warm-up)."""
import gc, sys, time, collections
from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
freeze = sys.argv[1] == "freeze"
ev = []; t0 = {}
def cb(ph, info):
    if ph == "start": t0[0] = time.perf_counter()
    else: ev.append((info["generation"], 1e3 * (time.perf_counter() - t0[0])))
scene, _ = load_bench_scene("broken_heart")
sims = [build_simulation(scene, "cpu", {"solver.cpu_threads": t})[0] for t in (1, 2)]
for s in sims:
    for _ in range(20): s.step()
if freeze:
    gc.collect(); gc.freeze()
gc.callbacks.append(cb)
ms = []
for k in range(600):
    for s in sims:
        t = time.perf_counter(); s.step(); ms.append(1e3 * (time.perf_counter() - t))
print(sys.argv[1], "collections:", collections.Counter(g for g, _ in ev), "gen2 ms:", [round(d, 1) for g, d in ev if g == 2][:8], "gen1 max ms:", round(max([d for g, d in ev if g == 1] or [0]), 2), "step max", round(max(ms), 1))
