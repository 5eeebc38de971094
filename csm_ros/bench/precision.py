"""What float64 costs: one scene stepped with ``solver.precision`` float32 and float64 in
alternating blocks of one run (`speed.alternating_variants`), per-step statistics of each,
their ratio, and how far the two runs end apart (positions, or the counts once fracture made
them differ).
"""

from __future__ import annotations

import numpy as np

from csm_ros.spec.params import PRECISIONS

from .scene_source import load_bench_scene
from .speed import alternating_variants


def run_precision(scene_name: str, device: str, *, steps: int, warmup: int, block: int = 10) -> dict:
    scene, notes = load_bench_scene(scene_name)
    variants = {p: {"overrides": {"solver.precision": p}} for p in PRECISIONS}
    sims, stats, more = alternating_variants(scene, device, variants, steps=steps, warmup=warmup, block=block)
    single, double = sims["float32"], sims["float64"]
    same = single.particle_count == double.particle_count
    diff = float(np.abs(single.positions() - double.positions()).max()) if same and single.particle_count else None
    return {
        "scene": scene.name, "source": scene_name, "device": single.device,
        "counts": {p: [sims[p].particle_count, sims[p].cluster_count] for p in PRECISIONS},
        "steps": {p: stats[p] for p in PRECISIONS},
        "ratio_mean": stats["float64"]["mean_ms"] / stats["float32"]["mean_ms"],
        "ratio_median": stats["float64"]["median_ms"] / stats["float32"]["median_ms"],
        "max_position_difference_m": diff, "notes": sorted(set(notes) | set(more)),
    }


def precision_text(r: dict) -> str:
    from .report import table

    rows = [[p, s["mean_ms"], s["median_ms"], s["p99_ms"], s["max_ms"], s["count"], "/".join(map(str, r["counts"][p]))]
            for p, s in r["steps"].items()]
    end = (f"largest position difference at the end {r['max_position_difference_m']:.3g} m"
           if r["max_position_difference_m"] is not None else "the runs end with different particle counts (fracture)")
    return "\n".join([
        f"scene {r['scene']} on {r['device']} (alternating blocks)",
        table(["precision", "mean ms", "median", "p99", "max", "steps", "particles/clusters at the end"], rows),
        f"float64 / float32: mean {r['ratio_mean']:.2f}x, median {r['ratio_median']:.2f}x; {end}"])
