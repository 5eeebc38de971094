"""What kinematic colliders cost: the scene alone against the scene with N colliders around its
body, each moved every step (a pose sample per collider and step, as a robot streams them), in
alternating blocks of steps, each step's wrenches taken as the node takes them (after their
rows arrived: no host read between steps). It prints the step time of both variants (mean,
median, p99, max). The colliders are spheres, capsules, boxes and cylinders spread
over the body's top face, pressed 2 cm into it (no gravity in either variant), so each touches
particles every step.

The whole-step difference includes what the contacts make the rest of the step do (a body at
rest skips its strain-limiting passes; one pressed by 16 colliders runs them), so the colliders'
own cost is measured too, as a share of the step with colliders: the device work of their
kernels (on a GPU the kernels' device time from Warp's CUDA activity timing of eager steps,
which run the kernels a replayed graph runs; on the CPU their stage in a profiled pass) plus
the simulation thread's host work per step (`ColliderStage.prepare`: the sample rows and their
upload). Taking the pose samples (`Collider.accept_pose`, on the node's executor thread, not
the simulation thread) is timed apart.

That share reads lower on a slow host (its step with colliders is longer) and the eager
activity timing adds a floor of several microseconds to every kernel, so the colliders' device
work is also measured where it runs, in replayed graphs (`graph_share`): a graph of the collider
stage's launches of one step alone against the step's own graph, each replayed back to back
(the host only enqueues them, so the device never waits for it).
"""

from __future__ import annotations

import math
import time

import numpy as np
import warp as wp

from .scene_source import load_bench_scene
from .speed import build_simulation, profile_stages
from .timing import interleaved, summarize, time_calls

SHAPES = (("sphere", (0.08,)), ("capsule", (0.1, 0.06)), ("box", (0.12, 0.12, 0.12)), ("cylinder", (0.12, 0.06)))


def add_colliders(sim, count: int) -> list:
    """`count` colliders over the top of the body, touching it; returns (collider, base position)."""
    from csm_ros.solver.contact.colliders import Collider

    x = sim.positions()
    lo, hi = x.min(0), x.max(0)
    out = []
    for i in range(count):
        shape, dims = SHAPES[i % len(SHAPES)]
        a = (i + 0.5) / count
        base = np.array([lo[0] + a * (hi[0] - lo[0]), hi[1] + 0.06 - 0.02, 0.5 * (lo[2] + hi[2])])
        c = Collider(shape, dims, position=base)
        sim.control.add(f"collider_{i}", c)
        out.append((c, base))
    return out


def run_colliders(scene_name: str, device: str, *, count: int, steps: int, warmup: int, block: int) -> dict:
    scene, notes = load_bench_scene(scene_name)
    overrides = {"solver.gravity": (0.0, 0.0, 0.0)}
    plain, more = build_simulation(scene, device, overrides)
    notes = set(notes) | set(more)
    with_colliders, more = build_simulation(scene, device, overrides)
    notes |= set(more)
    colliders = add_colliders(with_colliders, count)
    dt = float(with_colliders.params.solver_dt)

    def step_with_poses():
        sim = with_colliders
        t1 = sim.time + dt
        for k, (c, base) in enumerate(colliders):  # small circles over the surface
            phase = 2.0 * math.pi * (t1 + k / max(1, count))
            c.accept_pose(base + 0.01 * np.array([math.cos(phase), 0.0, math.sin(phase)]), (0.0, 0.0, 0.0, 1.0), t1)
        report = sim.step()
        sim.solver.collider_stage.take_arrived()  # the wrenches of the steps arrived (what the node publishes)
        return report

    for _ in range(int(warmup)):
        plain.step()
        step_with_poses()
    rounds = max(1, -(-int(steps) // int(block)))
    samples = interleaved({"plain": plain.step, "colliders": step_with_poses}, plain.device, rounds, block)
    stats = {k: summarize(v) for k, v in samples.items()}
    stage = with_colliders.solver.collider_stage
    with_colliders.solver.resolve()
    wrenches = stage.wrenches()
    base_ms, ms = stats["plain"]["median_ms"], stats["colliders"]["median_ms"]
    t1 = with_colliders.time + dt
    samples = [(tuple(b), (0.0, 0.0, 0.0, 1.0)) for _, b in colliders]
    intake_ms = summarize(time_calls(lambda: [c.accept_pose(p, q, t1) for (c, _), (p, q) in zip(colliders, samples)],
                                     "cpu", 50))["median_ms"]
    substeps = int(with_colliders.params.solver_substeps)
    prepare_ms = summarize(time_calls(lambda: stage.prepare(with_colliders.state.step, with_colliders.time, dt, substeps), with_colliders.device,
                                      50))["median_ms"]
    profiled = profile_stages(with_colliders, 20)
    profiled_plain = profile_stages(plain, 20)
    if wp.get_device(with_colliders.device).is_cuda:
        kernel_ms, device_step_ms, activities = device_share(with_colliders, step_with_poses, 10)
        kernel_source = "device time of the collider kernels (CUDA activity timing)"
    else:
        kernel_ms, device_step_ms, activities = profiled["stage_median_ms"].get("colliders", 0.0), None, {}
        kernel_source = "the colliders stage, profiled"
    own_ms = kernel_ms + prepare_ms
    for _ in range(8):  # (until the step replays its graph again: `device_share` dropped it on CUDA)
        launch = step_with_poses().launch
        if launch == "graph":
            break
    with_colliders.solver.resolve()
    graph_colliders_ms, graph_step_ms = graph_share(with_colliders, 100)  # (last: it leaves the simulation behind)
    return {
        "graph_colliders_ms": graph_colliders_ms, "graph_step_ms": graph_step_ms,
        "graph_percent": 100.0 * graph_colliders_ms / graph_step_ms if graph_step_ms > 0.0 else 0.0,
        "colliders_stage_ms": kernel_ms, "kernel_source": kernel_source, "device_step_ms": device_step_ms,
        "prepare_ms": prepare_ms, "intake_ms": intake_ms, "own_ms": own_ms, "activities": activities,
        "own_percent_of_step": 100.0 * own_ms / ms, "profiled": profiled, "profiled_plain": profiled_plain,
        "scene": scene.name, "device": plain.device, "particles": plain.particle_count,
        "clusters": plain.cluster_count, "colliders": count,
        "touching_particles": int(sum(w.touching for w in wrenches.values())),
        "colliders_touching": int(sum(w.touching > 0 for w in wrenches.values())),
        "plain": stats["plain"], "with_colliders": stats["colliders"],
        "overhead_ms": ms - base_ms, "overhead_percent": 100.0 * (ms - base_ms) / base_ms,
        "launch": launch,
        "notes": sorted(notes),
    }


#: The kernels of the collider stage (`kernels/colliders.py`), by the names Warp's timing gives them.
COLLIDER_KERNELS = ("collider_motion", "collider_contacts", "write_wrench_rows", "grasp_toughness")


def activity_kernel(name: str) -> str:
    """The kernel key of a CUDA activity named "forward kernel <key>_<hash>" (Warp's timing; the
    hash is absent where a module strips it), or "" for a copy, a memset or a builtin kernel."""
    if not name.startswith("forward kernel "):
        return ""
    key = name[len("forward kernel "):].removesuffix("_cuda_kernel_forward")
    head, _, tail = key.rpartition("_")
    return head if head and all(ch in "0123456789abcdef" for ch in tail) else key


def device_share(sim, step, steps: int) -> tuple[float, float, dict]:
    """(device time [ms] of the collider kernels per step, device time of everything per step,
    {activity: ms per step} of the ten costliest) over `steps` eager steps of `step` on a CUDA
    device (the kernels a replayed graph runs)."""
    use_graph = sim.solver.use_graph
    sim.solver.use_graph = False  # (the captured graph dropped: the kernels are timed by name)
    try:
        wp.synchronize_device(sim.device)
        wp.timing_begin(cuda_filter=wp.TIMING_ALL)
        for _ in range(int(steps)):
            step()
        wp.synchronize_device(sim.device)
        results = wp.timing_end()
    finally:
        sim.solver.use_graph = use_graph
    own = sum(r.elapsed for r in results if activity_kernel(r.name) in COLLIDER_KERNELS)
    by_name: dict[str, float] = {}
    for r in results:
        by_name[r.name] = by_name.get(r.name, 0.0) + r.elapsed / steps
    top = dict(sorted(by_name.items(), key=lambda kv: -kv[1])[:10])
    return own / steps, sum(r.elapsed for r in results) / steps, top


def graph_share(sim, replays: int) -> tuple[float, float]:
    """(time [ms] of one replay of a graph of the collider stage's launches of a step alone, of
    one replay of the step's captured graph) of `sim` (a simulation with colliders whose step is
    captured), each graph replayed `replays` times back to back: on CUDA between two timing
    events on the device's stream (device time: the host only enqueues the replays), on the
    CPU by the wall clock (a CPU replay runs on the calling thread). The replays move the state
    on without the host's bookkeeping (the step mirror's device counter runs ahead of it, the
    colliders read the sample slots of earlier steps): call it last."""
    from csm_ros.solver.step import host_threads  # noqa: PLC0415
    from csm_ros.solver.step.solver import GRIP_TOUGHNESS_SCALE  # noqa: PLC0415

    solver, state, stage = sim.solver, sim.state, sim.solver.collider_stage
    step_graph = solver.graph
    if step_graph is None or stage is None or not stage.count:
        return 0.0, 0.0
    dev = wp.get_device(sim.device)
    substeps = int(sim.params.solver_substeps)
    counter = solver.mirror.step_counter

    def colliders_alone() -> None:  # (what `Solver._run_device_step` launches for the colliders)
        stage.begin_step(counter)
        for sub in range(substeps):
            stage.run(solver, state, sub, substeps)
        if solver.pipeline.fracture:
            stage.end_step(solver, state, GRIP_TOUGHNESS_SCALE)
        stage.record(counter)

    wp.synchronize_device(dev)
    alone = host_threads.capture(dev, 1, colliders_alone)

    def per_replay(graph) -> float:
        host_threads.capture_launch(graph)  # (a first launch instantiates a CUDA graph)
        wp.synchronize_device(dev)
        if dev.is_cuda:
            start, end = wp.Event(dev, enable_timing=True), wp.Event(dev, enable_timing=True)
            dev.stream.record_event(start)
            for _ in range(int(replays)):
                host_threads.capture_launch(graph)
            dev.stream.record_event(end)
            return wp.get_event_elapsed_time(start, end) / int(replays)
        t0 = time.perf_counter()
        for _ in range(int(replays)):
            host_threads.capture_launch(graph)
        wp.synchronize_device(dev)
        return 1e3 * (time.perf_counter() - t0) / int(replays)

    alone_ms = per_replay(alone)
    step_ms = per_replay(step_graph)
    return alone_ms, step_ms


def add_arguments(p) -> None:
    p.add_argument("--scene", default="bar")
    p.add_argument("--device", default="auto")
    p.add_argument("--count", type=int, default=16, help="colliders")
    p.add_argument("--steps", type=int, default=100, help="timed steps of each variant")
    p.add_argument("--warmup", type=int, default=10)
    p.add_argument("--block", type=int, default=5, help="steps per alternating block")
    p.add_argument("--json", metavar="PATH", help="also write the result as JSON to PATH")


def main(args) -> int:
    import json

    r = run_colliders(args.scene, args.device, count=args.count, steps=args.steps, warmup=args.warmup,
                      block=args.block)
    print(f"{r['scene']} on {r['device']}: {r['particles']} particles, {r['colliders']} colliders "
          f"({r['colliders_touching']} touching {r['touching_particles']} particles), launch {r['launch']}")
    for label, key, count in (("step, 0 colliders:", "plain", 0), ("step, N colliders:", "with_colliders", r["colliders"])):
        t = r[key]
        print(f"  {label.replace('N', str(count))} mean {t['mean_ms']:.3f}  median {t['median_ms']:.3f}  "
              f"p99 {t['p99_ms']:.3f}  max {t['max_ms']:.3f} ms  ({t['count']} steps)")
    print(f"  median difference: +{r['overhead_ms']:.3f} ms ({r['overhead_percent']:+.1f} % of the step without)")
    print(f"  the colliders' own work: {r['own_ms']:.3f} ms = {r['own_percent_of_step']:.1f} % of the step "
          f"({r['kernel_source']} {r['colliders_stage_ms']:.3f} ms"
          + (f" of {r['device_step_ms']:.3f} ms device time per step" if r["device_step_ms"] else "")
          + f"; the sample upload {r['prepare_ms']:.3f} ms on the simulation thread)")
    print(f"  in replayed graphs: the colliders' launches alone {r['graph_colliders_ms']:.4f} ms, the step "
          f"{r['graph_step_ms']:.4f} ms: {r['graph_percent']:.1f} % ({'device time' if 'cuda' in str(r['device']) else 'wall time'}"
          f" of back-to-back replays)")
    stages, stages_plain = r["profiled"]["stage_median_ms"], r["profiled_plain"]["stage_median_ms"]
    print("  profiled stages, median ms (0 colliders -> N): " + ", ".join(
        f"{name} {stages_plain.get(name, 0.0):.3f} -> {ms:.3f}" for name, ms in stages.items()))
    print(f"  taking {r['colliders']} pose samples (the executor thread): {r['intake_ms']:.3f} ms")
    if r["activities"]:
        print("  costliest device activities of an eager step with colliders (ms per step):")
        for name, ms in r["activities"].items():
            print(f"    {ms:8.4f}  {name}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(r, f, indent=2)
    return 0
