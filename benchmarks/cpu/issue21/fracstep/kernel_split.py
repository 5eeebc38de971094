"""Thread CPU time per kernel of profiled (eager) steps, split into steps whose fracture stage
changed the topology and steps where it did not: which kernels a topology change adds (the
mean per changing step minus the mean per quiet step), and the fracture stage's own kernels
(those `FractureStage.record` launches) per step, mean / median / p99 / max. Each launch's
arguments are packed before its native call is timed (a replayed step packs nothing; copies and
memsets are left out). One host thread: run under
``taskset -c 1``. usage: python kernel_split.py SCENE WARMUP STEPS [key=value ...]"""
import collections
import sys
import time

import numpy as np
import warp as wp

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.kernels import topology_change as tk
from csm_ros.solver.step import host_threads
from csm_ros.solver.topology.fracture import FractureStage

name, warm, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
over = dict(kv.split("=", 1) for kv in sys.argv[4:])
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu", over)
for _ in range(warm):
    sim.step()
on = [False]
step_tot = collections.Counter()
stage = [False]
stage_tot = [0.0, 0]
stage_kernels = collections.Counter()  # the stage's kernels, summed over the changing steps
step_stage = collections.Counter()
step_launches = collections.Counter()
stage_launches = collections.Counter()  # (changing steps)
#: one-thread bookkeeping kernels of the stage: their time is the cost of a launch itself
BOOKKEEPING = ("fracture_begin", "selection_start", "_zero_first", "split_fits", "outlier_fits", "link_round_start",
               "commit_counts", "advance_event_head", "next_round", "finish_rounds")
record = FractureStage.record


def recording(self, *a, **k):
    stage[0] = True
    try:
        return record(self, *a, **k)
    finally:
        stage[0] = False


FractureStage.record = recording


kname = lambda a, k: getattr(a[0], "key", str(a[0])).split(".")[-1].replace("__rows", "") if a else "?"  # noqa: E731
def timed_native(launch):
    """`launch` (wp.launch or wp.launch_tiled) with its arguments packed first (untimed) and
    only the native call timed: what a replayed step runs."""
    def native(*a, **k):
        if not on[0] or k.get("record_cmd"):
            return launch(*a, **k)
        key = kname(a, k)
        on[0] = False
        try:
            cmd = launch(*a, record_cmd=True, **k)
            t = time.thread_time()
            cmd.launch()
            dt = time.thread_time() - t
        finally:
            on[0] = True
        step_tot[key] += dt
        if stage[0]:
            stage_tot[0] += dt
            stage_tot[1] += 1
            step_stage[key] += dt
            step_launches[key] += 1
    return native


wp.launch, wp.launch_tiled = timed_native(wp.launch), timed_native(wp.launch_tiled)
groups = {True: collections.Counter(), False: collections.Counter()}
count = {True: 0, False: 0}
step_cpu = {True: 0.0, False: 0.0}
stage_ms = {True: [], False: []}
for _ in range(steps):
    step_tot.clear()
    stage_tot[:] = [0.0, 0]
    on[0] = True
    t0 = time.thread_time()
    report = sim.step(profile=True)
    on[0] = False
    dt = time.thread_time() - t0
    sim.solver.fracture.resolve()
    changed = bool(sim.solver.fracture.last_counters[tk.CHANGED])
    if changed:
        stage_kernels.update(step_stage)
        stage_launches.update(step_launches)
    step_stage.clear()
    step_launches.clear()
    groups[changed].update(step_tot)
    count[changed] += 1
    step_cpu[changed] += dt
    stage_ms[changed].append((1e3 * stage_tot[0], stage_tot[1]))
nc, nq = max(count[True], 1), max(count[False], 1)
print(f"{name}: {count[True]} changing steps, {count[False]} quiet; step thread CPU ms: changing "
      f"{1e3 * step_cpu[True] / nc:.3f}, quiet {1e3 * step_cpu[False] / nq:.3f}")
keys = set(groups[True]) | set(groups[False])
extra = {k: 1e3 * (groups[True][k] / nc - groups[False][k] / nq) for k in keys}
print(f"{'kernel':36s} {'changing':>9s} {'quiet':>9s} {'added':>9s}  (ms per step)")
for k in sorted(keys, key=lambda k: -extra[k])[:40]:
    print(f"{k:36s} {1e3 * groups[True][k] / nc:9.3f} {1e3 * groups[False][k] / nq:9.3f} {extra[k]:9.3f}")
print(f"{'sum of kernels added':36s} {sum(v for v in extra.values()):29.3f}")
for changed in (True, False):
    if stage_ms[changed]:
        a = np.array([m for m, _ in stage_ms[changed]])
        n = np.mean([c for _, c in stage_ms[changed]])
        print(f"fracture stage kernels, {'changing' if changed else 'quiet'} steps: mean {a.mean():.3f} median "
              f"{np.median(a):.3f} p99 {np.percentile(a, 99):.3f} max {a.max():.3f} ms ({n:.1f} launches per step)")
book = [k for k in BOOKKEEPING if stage_launches[k]]
if book and stage_ms[True]:
    per_launch = sum(stage_kernels[k] for k in book) / sum(stage_launches[k] for k in book)
    a = np.array([m - 1e3 * per_launch * c for m, c in stage_ms[True]])
    print(f"a launch's own cost (the one-thread bookkeeping kernels): {1e6 * per_launch:.2f} us; fracture stage "
          f"kernels net of it, changing steps: mean {a.mean():.3f} median {np.median(a):.3f} "
          f"p99 {np.percentile(a, 99):.3f} max {a.max():.3f} ms")
print("fracture stage kernels per changing step (ms):")
for k, v in sorted(stage_kernels.items(), key=lambda kv: -kv[1]):
    print(f"  {k:34s} {1e3 * v / nc:8.3f}")
