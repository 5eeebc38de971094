"""What graph replay saves: the same scene stepped with the captured step replayed (the default)
and with every kernel launched from Python (``solver.use_graph = False``), in alternating blocks
of one run, plus a check that both end in the same state.
"""

from __future__ import annotations

import numpy as np

from .scene_source import load_bench_scene
from .speed import alternating_variants


def run_graph(scene_name: str, device: str, *, steps: int, warmup: int, block: int = 10) -> dict:
    scene, notes = load_bench_scene(scene_name)
    sims, stats, more = alternating_variants(scene, device, {"graph": {"use_graph": True}, "eager": {"use_graph": False}},
                                             steps=steps, warmup=warmup, block=block)
    notes = sorted(set(notes) | set(more))
    g, e = sims["graph"], sims["eager"]
    same_shape = g.particle_count == e.particle_count
    diff = float(np.abs(g.positions() - e.positions()).max()) if same_shape and g.particle_count else 0.0
    return {
        "scene": scene.name, "source": scene_name, "device": g.device, "particles": g.particle_count,
        "clusters": g.cluster_count, "graph": stats["graph"], "eager": stats["eager"],
        "ratio_eager_over_graph": stats["eager"]["median_ms"] / stats["graph"]["median_ms"],
        "graph_replayed": bool(g.solver.use_graph), "same_particle_count": same_shape,
        "max_position_difference_m": diff, "notes": notes,
    }


def graph_text(r: dict) -> str:
    from .report import table

    rows = [[k, r[k]["median_ms"], r[k]["p5_ms"], r[k]["p95_ms"], r[k]["count"]] for k in ("graph", "eager")]
    return "\n".join([
        f"scene {r['scene']} on {r['device']}: {r['particles']} particles, {r['clusters']} clusters",
        table(["step", "ms/step median", "p5", "p95", "steps"], rows),
        f"eager / graph = {r['ratio_eager_over_graph']:.3f}x; graph replayed: {r['graph_replayed']}; "
        f"largest position difference at the end {r['max_position_difference_m']:.3g} m"])
