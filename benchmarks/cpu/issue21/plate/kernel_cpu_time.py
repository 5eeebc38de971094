"""Thread CPU time per kernel of the profiled (eager) steps of a scene: `host_threads.launch`,
`wp.launch`, `wp.launch_tiled`, ``array.zero_`` and `wp.copy` wrapped, each call timed with
`time.thread_time` (one host thread: run under ``taskset -c 1``); prints the per-stage wall
times of `Simulation.step(profile=True)` and the kernels by time per step.
usage: python kernel_cpu_time.py SCENE WARMUP STEPS"""
import sys, time, collections
import warp as wp
from csm_ros.solver.step import host_threads
from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation

scene_name = sys.argv[1]; warm = int(sys.argv[2]); steps = int(sys.argv[3])
scene, _ = load_bench_scene(scene_name)
sim, _ = build_simulation(scene, "cpu")
for _ in range(warm):
    sim.step()
tot = collections.defaultdict(float); cnt = collections.Counter()
on = [False]
def wrap(fn, label):
    def w(*a, **k):
        if not on[0]:
            return fn(*a, **k)
        name = label(a, k)
        t = time.thread_time()
        on[0] = False
        try:
            return fn(*a, **k)
        finally:
            on[0] = True
            tot[name] += time.thread_time() - t; cnt[name] += 1
    return w
kname = lambda a, k: getattr(a[0], "key", str(a[0])).split(".")[-1] if a else "?"
host_threads.launch = wrap(host_threads.launch, kname)
wp.launch = wrap(wp.launch, lambda a, k: "wp:" + kname(a, k))
wp.launch_tiled = wrap(wp.launch_tiled, lambda a, k: "wpt:" + kname(a, k))
wp.array.zero_ = wrap(wp.array.zero_, lambda a, k: "zero_%d" % a[0].size)
wp.copy = wrap(wp.copy, lambda a, k: "copy")
t0 = time.thread_time(); stage_tot = collections.defaultdict(float)
for _ in range(steps):
    on[0] = True
    r = sim.step(profile=True)
    on[0] = False
    for n, ms in r.timings.items(): stage_tot[n] += ms
print("stages ms/step:", {k: round(v/steps, 3) for k, v in sorted(stage_tot.items(), key=lambda kv: -kv[1])})
for n, v in sorted(tot.items(), key=lambda kv: -kv[1])[:40]:
    print(f"{n:40s} {1e3*v/steps:8.3f} ms/step  {cnt[n]/steps:6.1f} calls/step")
