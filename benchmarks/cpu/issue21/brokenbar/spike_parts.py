"""What a spike step of a bundled scene is made of, on the CPU: for every timed step above
`LIMIT_MS` of thread CPU time, or that did not replay the captured graph, its launch kind and
the thread CPU time of the buffer growth (`Solver._grow_if_due`), the graph capture
(`Solver._capture`), the launch of the graph, and the garbage collections by generation that
ran inside it (with the count of objects the collector tracks after it). ``--settle``: the
heap settled after the warm-up (`runner.heap.settle`, as csm_bench and the node do).
usage: python spike_parts.py SCENE WARMUP STEPS [--settle]  (one host thread: taskset -c 1)"""
import collections
import gc
import sys
import time

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.runner import heap
from csm_ros.solver.step import host_threads
from csm_ros.solver.step import solver as solver_module

LIMIT_MS = 12.0
name, warm, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
parts = collections.defaultdict(float)


def timed(owner, attr, label):
    fn = getattr(owner, attr)

    def wrapper(*a, **k):
        t = time.thread_time()
        try:
            return fn(*a, **k)
        finally:
            parts[label] += 1e3 * (time.thread_time() - t)
    setattr(owner, attr, wrapper)


timed(solver_module.Solver, "_grow_if_due", "grow")
timed(solver_module.Solver, "_capture", "capture")
timed(host_threads, "capture_launch", "launch")
started = [0.0]


def on_gc(phase, info):
    if phase == "start":
        started[0] = time.thread_time()
    else:
        parts[f"gc{info['generation']}"] += 1e3 * (time.thread_time() - started[0])


gc.callbacks.append(on_gc)
for _ in range(warm):
    sim.step()
if "--settle" in sys.argv[4:]:
    heap.settle()
print(f"# {name}: {steps} steps after {warm}, settle {'--settle' in sys.argv[4:]}")
for s in range(warm, warm + steps):
    parts.clear()
    t = time.thread_time()
    r = sim.step()
    ms = 1e3 * (time.thread_time() - t)
    if r.launch != "graph" or ms > LIMIT_MS:
        print(f"step {s} {r.launch}{'+fracture' if r.fractures else ''}: {ms:.1f} ms;",
              ", ".join(f"{k} {v:.1f}" for k, v in sorted(parts.items())), f"; tracked objects {len(gc.get_objects())}")
