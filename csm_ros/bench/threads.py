"""Host-thread scaling of the CPU step: scenes stepped with ``solver.cpu_threads`` = 1, 2, 4,
... N in alternating blocks of one run (`speed.alternating_variants`: a shared machine's drift
hits every thread count alike), with the speed-up over one thread and a check that every
thread count ends in the same state as one thread (bit for bit: `solver.host_threads`).
"""

from __future__ import annotations

import numpy as np

from .scene_source import load_bench_scene
from .speed import alternating_variants

#: Scenes timed when none is named (every bundled scene).
DEFAULT_SCENES = ("bar", "broken_heart", "projectile_plate_brittle", "projectile_plate_ductile", "twisting_bar",
                  "twisting_bar_fracture", "fracturing_ball", "drop_with_hold", "pile")


def default_thread_counts(most: int | None = None) -> list[int]:
    """1, 2, 4, ... up to `most` (default: the cores this process may use), `most` included."""
    from csm_ros.solver.step.host_threads import default_threads

    most = int(most or default_threads())
    out, t = [], 1
    while t < most:
        out.append(t)
        t *= 2
    return out + [most]


def run_threads_scene(scene_name: str, threads: list[int], *, steps: int, warmup: int, block: int) -> dict:
    """Time one scene at each thread count of `threads` on the CPU."""
    scene, notes = load_bench_scene(scene_name)
    variants = {f"{t}": {"overrides": {"solver.cpu_threads": int(t)}} for t in threads}
    sims, stats, more = alternating_variants(scene, "cpu", variants, steps=steps, warmup=warmup, block=block)
    base_name = f"{threads[0]}"
    base = sims[base_name]
    rows = []
    for t in threads:
        sim = sims[f"{t}"]
        s = stats[f"{t}"]
        b = stats[base_name]
        same = (sim.particle_count == base.particle_count and sim.cluster_count == base.cluster_count
                and np.array_equal(sim.positions(), base.positions())
                and np.array_equal(sim.velocities(), base.velocities()))
        rows.append({
            "cpu_threads": int(t), "threads_used": int(sim.solver.cpu_threads_for()), "step": s,
            "speedup_median": b["median_ms"] / s["median_ms"], "speedup_mean": b["mean_ms"] / s["mean_ms"],
            "same_state_as_first": bool(same),
        })
    return {"scene": scene.name, "source": scene_name, "particles": base.particle_count,
            "clusters": base.cluster_count, "steps_each": int(stats[base_name]["count"]), "warmup": int(warmup),
            "runs": rows, "realtime_60hz": {f"{r['cpu_threads']}": r["step"]["max_ms"] <= 1e3 / 60.0 for r in rows},
            "notes": sorted(set(notes) | set(more))}


def run_threads(scenes: list[str], threads: list[int], *, steps: int, warmup: int, block: int) -> dict:
    return {"threads": [int(t) for t in threads],
            "scenes": [run_threads_scene(s, threads, steps=steps, warmup=warmup, block=block) for s in scenes]}


def threads_text(r: dict) -> str:
    from .report import table

    rows = []
    for sc in r["scenes"]:
        for run in sc["runs"]:
            s = run["step"]
            rows.append([sc["scene"], sc["particles"], run["cpu_threads"], run["threads_used"], s["mean_ms"],
                         s["median_ms"], s["p99_ms"], s["max_ms"], run["speedup_median"], run["speedup_mean"],
                         "yes" if s["max_ms"] <= 1e3 / 60.0 else "no", "yes" if run["same_state_as_first"] else "NO"])
    lines = [table(["scene", "particles", "cpu_threads", "used", "ms/step mean", "median", "p99", "max",
                    "speed-up median", "mean", "max <= 16.7 ms", "same state"], rows),
             "speed-up: the first thread count's time over this one's (alternating blocks of one run); "
             "used: threads the step ran on (a small scene uses fewer); same state: positions and velocities "
             "bit-identical to the first thread count's at the end"]
    for sc in r["scenes"]:
        for n in sc.get("notes", []):
            lines.append(f"note ({sc['scene']}): {n}")
    return "\n".join(lines)
