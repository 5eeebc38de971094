""""Only what the scene needs" (DESIGN.md): what pruning saves, measured in one run.

1. Stages: the scene with the pruned pipeline against the same scene with
   a benchmark-only solver subclass with every stage on (``Solver.ALL_STAGES``: plasticity, strain limiting, planes,
   projectiles, fracture). By default the scene is made elastic-only first (yield inf, flow
   rate 0, fracture off), so the pruned pipeline is the smallest one; the two simulations are
   stepped in alternating blocks so a shared machine's drift affects both alike.
2. Publishing: the per-cloud staging (device-to-host copy) and packing the node skips when
   `points` has no subscriber, timed on the same scene (no ROS graph; needs the ROS 2 Python
   message packages, otherwise this part is reported as unavailable).
"""

from __future__ import annotations

from .scene_source import load_bench_scene
from .speed import alternating_variants

#: Overrides that make a scene elastic-only.
ELASTIC_ONLY = {"material.yield": float("inf"), "material.flow_rate": 0.0, "fracture.enabled": False}


def run_pruning(scene_name: str, device: str, *, steps: int, warmup: int, block: int = 5,
                publish_repeats: int = 30, keep_features: bool = False) -> dict:
    scene, notes = load_bench_scene(scene_name)
    overrides = {} if keep_features else dict(ELASTIC_ONLY)
    sims, stats, more = alternating_variants(
        scene, device, {"pruned": {"overrides": overrides}, "forced": {"overrides": overrides, "force_all_stages": True}},
        steps=steps, warmup=warmup, block=block)
    notes = sorted(set(notes) | set(more))
    pruned_ms, forced_ms = stats["pruned"]["median_ms"], stats["forced"]["median_ms"]
    pruned_stages = list(sims["pruned"].solver.pipeline.stages)
    forced_stages = list(sims["forced"].solver.pipeline.stages)
    result = {
        "scene": scene.name, "source": scene_name, "device": sims["pruned"].device,
        "elastic_only_overrides": overrides, "particles": sims["pruned"].particle_count,
        "clusters": sims["pruned"].cluster_count,
        "pruned": {"stages": pruned_stages, "step": stats["pruned"]},
        "forced": {"stages": forced_stages, "step": stats["forced"]},
        "stages_pruned_away": [s for s in forced_stages if s not in pruned_stages],
        "ratio_forced_over_pruned": forced_ms / pruned_ms,
        "saving_ms": forced_ms - pruned_ms,
        "saving_percent": 100.0 * (forced_ms - pruned_ms) / forced_ms,
        "notes": notes,
    }
    try:
        from .node_e2e import publish_path_cost
    except ImportError as exc:  # pragma: no cover - only without ROS 2 Python packages
        result["publishing"] = {"available": False, "reason": f"ROS 2 Python packages not importable: {exc}"}
        return result
    try:
        cost = publish_path_cost(sims["pruned"], publish_repeats)
    except ImportError as exc:
        result["publishing"] = {"available": False, "reason": f"ROS 2 Python packages not importable: {exc}"}
        return result
    skipped = cost["staging_and_packing"]["median_ms"]
    cost.update({"available": True, "without_subscriber_ms": 0.0, "saving_ms": skipped,
                 "saving_percent_of_step_plus_publish": 100.0 * skipped / (pruned_ms + skipped)})
    result["publishing"] = cost
    return result


def pruning_text(r: dict) -> str:
    from .report import table

    rows = [[k, r[k]["step"]["median_ms"], r[k]["step"]["p5_ms"], r[k]["step"]["p95_ms"], r[k]["step"]["count"],
             ", ".join(r[k]["stages"])] for k in ("pruned", "forced")]
    out = [f"scene {r['scene']} on {r['device']}: {r['particles']} particles, {r['clusters']} clusters"
           + (" (made elastic-only)" if r["elastic_only_overrides"] else ""),
           table(["pipeline", "ms/step median", "p5", "p95", "steps", "stages"], rows),
           f"all stages forced on / pruned = {r['ratio_forced_over_pruned']:.3f}x; pruning saves "
           f"{r['saving_ms']:.3f} ms per step ({r['saving_percent']:.1f} % of the forced step); "
           f"pruned away: {', '.join(r['stages_pruned_away']) or 'nothing'}"]
    pub = r.get("publishing", {})
    if pub.get("available"):
        rows = [["staging (device -> host)", pub["staging"]["median_ms"], pub["staging"]["p95_ms"]],
                ["message (packed_points_to_cloud)", pub["packing"]["median_ms"], pub["packing"]["p95_ms"]],
                ["staging + packing (skipped without subscriber)", pub["staging_and_packing"]["median_ms"],
                 pub["staging_and_packing"]["p95_ms"]],
                ["serialize_message (done by rclpy on publish)", pub["serialize"]["median_ms"],
                 pub["serialize"]["p95_ms"]]]
        if "fields_staging_and_packing" in pub:
            f = pub["fields_staging_and_packing"]
            rows.append(["(for comparison: per-field staging + points_to_cloud)", f["median_ms"], f["p95_ms"]])
        out.append(f"\npublishing one cloud of {pub['points']} points ({pub['bytes']} bytes serialized):")
        out.append(table(["path", "ms median", "p95"], rows))
        out.append(f"no subscriber: none of it runs; saving {pub['saving_ms']:.3f} ms per step "
                   f"({pub['saving_percent_of_step_plus_publish']:.1f} % of step + staging + packing)")
    elif pub:
        out.append(f"publishing part unavailable: {pub['reason']}")
    out += [f"note: {n}" for n in r["notes"]]
    return "\n".join(out)
