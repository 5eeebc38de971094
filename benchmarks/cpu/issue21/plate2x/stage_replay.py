"""Thread CPU time per kernel of the collision stage, the stage replayed REPS times from the
same state (positions and velocities restored before each) at each of the steps AT of a bundled
scene; prints the median per kernel and of the whole stage (eager launches: a small kernel's
figure is mostly its Python launch). One host thread: run under ``taskset -c 1``.
usage: python stage_replay.py AT(comma-separated steps) REPS [SCENE]"""
import sys, time, collections
import numpy as np
import warp as wp
from csm_ros.solver.step import host_threads
from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
at = [int(a) for a in sys.argv[1].split(",")]; reps = int(sys.argv[2])
scene, _ = load_bench_scene(sys.argv[3] if len(sys.argv) > 3 else "ref:projectilePlateBrittleStrong")
sim, _ = build_simulation(scene, "cpu")
sol = sim.solver; cs = sol.collisions; st = sim.state
orig = host_threads.launch
cur = collections.defaultdict(float)
def wrap(kernel, *a, **k):
    t = time.thread_time()
    r = orig(kernel, *a, **k)
    cur[getattr(kernel, "key", "?").split(".")[-1]] += time.thread_time() - t
    return r
res = collections.defaultdict(list); tot = []
done = 0
for target in at:
    while done < target:
        sim.step(); done += 1
    x0 = wp.clone(st.particle_q); v0 = wp.clone(st.particle_qd)
    per = collections.defaultdict(list); whole = []
    for _ in range(reps):
        wp.copy(st.particle_q, x0); wp.copy(st.particle_qd, v0)
        cur.clear(); host_threads.launch = wrap
        t = time.thread_time(); cs.run(sol, st, None, first=True); whole.append(time.thread_time() - t)
        host_threads.launch = orig
        for k, v in cur.items(): per[k].append(v)
    wp.copy(st.particle_q, x0); wp.copy(st.particle_qd, v0)
    for k, v in per.items(): res[k].append(1e3 * np.median(v))
    tot.append(1e3 * np.median(whole))
print(f"{'STAGE':28s} " + " ".join(f"{v:.3f}" for v in tot) + f"   mean {np.mean(tot):.3f}")
for k, v in sorted(res.items(), key=lambda kv: -np.mean(kv[1])):
    if np.mean(v) > 0.01: print(f"{k:28s} " + " ".join(f"{x:.3f}" for x in v) + f"   mean {np.mean(v):.3f}")
