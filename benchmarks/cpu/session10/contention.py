"""Step a bundled scene on the CPU for 14 s while another process (a Python busy loop) takes a
core from 3 s to 9 s; print, per phase (quiet, busy, quiet again), the thread counts the step
ran on and its cost (mean, median, p99, max ms per step; prepare_step, where a capture happens,
untimed and followed by `heap.settle`, as the node does between frames).

    python benchmarks/cpu/session10/contention.py SCENE [CPU_THREADS]

CPU_THREADS: ``solver.cpu_threads`` (default 0: automatic, the cores other processes leave free).
"""
import subprocess
import sys
import time

import numpy as np

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.runner import heap

BUSY_FROM_S, BUSY_TO_S, RUN_S = 3.0, 9.0, 14.0


def main() -> None:
    scene_name = sys.argv[1]
    threads = int(sys.argv[2]) if len(sys.argv) > 2 else 0
    scene, _ = load_bench_scene(scene_name)
    sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": threads})
    for _ in range(30):
        sim.step()
    heap.settle()
    t0 = time.monotonic()
    busy = None
    rows = []
    while time.monotonic() - t0 < RUN_S:
        el = time.monotonic() - t0
        if busy is None and el > BUSY_FROM_S:
            busy = subprocess.Popen([sys.executable, "-c", "while True: pass"])
        if busy is not None and busy.poll() is None and el > BUSY_TO_S:
            busy.kill()
            busy.wait()
        if "capture" in sim.prepare_step():
            heap.settle(full=False)
        a = time.perf_counter()
        report = sim.step()
        rows.append((el, sim.solver.cpu_threads_for(), 1e3 * (time.perf_counter() - a), report.launch == "capture"))
    if busy is not None and busy.poll() is None:
        busy.kill()
    rows = np.array(rows)
    print(f"# {scene_name}, solver.cpu_threads={threads}, {len(rows)} steps")
    print("phase            threads  steps   mean     median   p99      max (ms)  captures in a step")
    for name, lo, hi in (("quiet 0-3 s", 0.0, BUSY_FROM_S), ("busy 3-9 s", BUSY_FROM_S, BUSY_TO_S),
                         ("quiet 9-14 s", BUSY_TO_S, RUN_S)):
        m = (rows[:, 0] >= lo) & (rows[:, 0] < hi)
        ms = rows[m, 2]
        used = ",".join(str(int(t)) for t in sorted(set(rows[m, 1])))
        print(f"{name:16s} {used:8s} {m.sum():6d}  {ms.mean():7.3f}  {np.median(ms):7.3f}  "
              f"{np.percentile(ms, 99):7.3f}  {ms.max():7.3f}  {int(rows[m, 3].sum())}")


if __name__ == "__main__":
    main()
