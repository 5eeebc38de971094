"""Where the CPU step's thread scaling goes (issue 21, all cores): per-step costs of a scene at
several thread counts and barrier spin budgets, each simulation run alone, the cost of one
split launch (two barriers) with an empty kernel, per thread count, and the cost of recording
(capturing) each scene's step per thread count.

    python scripts/thread_probe.py [--scenes broken_heart,projectile_plate_brittle]
        [--threads 1,4,8,16] [--spins 2048,65536] [--steps 100] [--warmup 60] [--captures 3]
        [--capture-only]

Prints mean / median / p99 / max ms per step, the split launches and barriers per step, the
microbenchmark's microseconds per split launch, and per scene and thread count the capture's
wall and thread CPU time (median and max of `--captures` captures; recording runs on the
calling thread only, so its CPU time leaves out other processes of a shared machine).
"""

import argparse
import time

import numpy as np
import warp as wp

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.bench.timing import summarize
from csm_ros.solver.step import host_threads


@wp.kernel
def _touch(x: wp.array(dtype=float)):
    i = wp.tid()
    x[i] = x[i] + 1.0


def split_cost(threads: int, launches: int = 200, rows: int = 16384, replays: int = 50) -> float:
    """Microseconds per launch of a trivial pass over `rows` rows at `threads` threads (1: not split)."""
    x = wp.zeros(rows, dtype=float, device="cpu")

    def body():
        for _ in range(launches):
            host_threads.launch(_touch, dim=rows, inputs=[x], device="cpu")

    graph = host_threads.capture("cpu", threads, body)
    for _ in range(3):
        host_threads.capture_launch(graph)
    t = time.perf_counter()
    for _ in range(replays):
        host_threads.capture_launch(graph)
    return 1e6 * (time.perf_counter() - t) / (replays * launches)


def capture_cost(name: str, threads: list[int], captures: int, warmup: int = 5) -> list[dict]:
    """Wall and thread CPU milliseconds of capturing `name`'s step at each thread count (the
    simulation stepped `warmup` steps on one thread first; the pool threads are started before,
    their one-time cost reported as the row of thread count 0)."""
    scene, _ = load_bench_scene(name)
    sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
    for _ in range(warmup):
        sim.step()
    solver, state, device = sim.solver, sim.state, wp.get_device("cpu")
    rows = []
    grow = getattr(getattr(host_threads, "_pool", None), "grow", None)
    if grow is not None:
        t, c = time.perf_counter(), time.thread_time()
        grow(max(threads), device)
        rows.append({"threads": 0, "wall_ms": [1e3 * (time.perf_counter() - t)], "cpu_ms": [1e3 * (time.thread_time() - c)]})
    for n in threads:
        wall, cpu = [], []
        host_threads.capture(device, n, lambda: solver._run_device_step(state, None))  # (first: module loads)
        for _ in range(captures):
            t, c = time.perf_counter(), time.thread_time()
            graph = host_threads.capture(device, n, lambda: solver._run_device_step(state, None))
            cpu.append(1e3 * (time.thread_time() - c))
            wall.append(1e3 * (time.perf_counter() - t))
            del graph
        rows.append({"threads": n, "wall_ms": wall, "cpu_ms": cpu})
    return rows


def scene_run(name: str, threads: int, steps: int, warmup: int) -> dict:
    scene, _ = load_bench_scene(name)
    sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": threads})
    for _ in range(warmup):
        sim.step()
    ms = []
    for _ in range(steps):
        t = time.perf_counter()
        sim.step()
        ms.append(1e3 * (time.perf_counter() - t))
    g = getattr(sim.solver, "_graph", None)
    s = summarize(ms)
    s.update(splits=getattr(g, "splits", 0), barriers=getattr(g, "barriers", 0), parts=getattr(g, "parts", 1),
             slow=[round(v, 1) for v in sorted(ms)[-3:]])
    return s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", default="broken_heart,projectile_plate_brittle")
    ap.add_argument("--threads", default="1,4,8,16")
    ap.add_argument("--spins", default="2048,65536")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--warmup", type=int, default=60)
    ap.add_argument("--captures", type=int, default=3, help="captures per scene and thread count (0: none)")
    ap.add_argument("--capture-only", action="store_true", help="only the capture costs")
    args = ap.parse_args()
    threads = [int(t) for t in args.threads.split(",")]
    spins = [int(s) for s in args.spins.split(",")]
    print(f"# cores visible: {host_threads.default_threads()}")
    for name in args.scenes.split(",") if args.captures > 0 else []:
        for r in capture_cost(name, threads, args.captures):
            what = "pool threads started (once)" if r["threads"] == 0 else f"threads {r['threads']:2d}"
            print(f"{name:26s} capture, {what}: wall median {np.median(r['wall_ms']):7.1f} max "
                  f"{max(r['wall_ms']):7.1f} ms; thread CPU median {np.median(r['cpu_ms']):7.1f} max "
                  f"{max(r['cpu_ms']):7.1f} ms", flush=True)
    if args.capture_only:
        return
    for spin in spins:
        host_threads.SPIN_PAUSES = spin
        costs = "  ".join(f"{t}: {split_cost(t):.2f}" for t in threads)
        print(f"spin {spin}: us per launch of a trivial 16k-row pass (split: 2 barriers), by threads: {costs}",
              flush=True)
    for name in args.scenes.split(","):
        for spin in spins:
            host_threads.SPIN_PAUSES = spin
            for t in threads:
                if t == 1 and spin != spins[0]:
                    continue
                r = scene_run(name, t, args.steps, args.warmup)
                print(f"{name:26s} threads {t:2d} (parts {r['parts']:2d}) spin {spin:6d}: mean {r['mean_ms']:7.3f} "
                      f"median {r['median_ms']:7.3f} p99 {r['p99_ms']:7.3f} max {r['max_ms']:7.3f} ms; "
                      f"{r['splits']} splits {r['barriers']} barriers per step; slowest {r['slow']}", flush=True)


if __name__ == "__main__":
    main()
