"""Size sweep on synthetic lattice bars: ms per step, particle-steps per second, cost growth.

The growth exponent b of ``ms = a * N^b`` is a least-squares fit in log-log space over all
sizes and over the larger half of them (small sizes are launch-bound on a GPU); b close to 1
means cost linear in the particle count.
"""

from __future__ import annotations

import math
import time

import numpy as np

from .speed import build_simulation
from .synthetic import synthetic_scene
from .timing import summarize, time_calls

#: Default sizes (particles): the CPU sweep stops early so it finishes in minutes.
CPU_SIZES = (20_000, 40_000, 80_000, 160_000, 320_000)
CUDA_SIZES = (20_000, 50_000, 100_000, 200_000, 500_000, 1_000_000, 2_000_000, 4_000_000)

#: Solver settings of the sweep: the broken heart's iteration count, no gravity, a small
#: initial stretch so every cluster is deformed and the body vibrates.
BASE_PARAMS = {"solver.constraint_iterations": 4, "solver.gravity": (0.0, 0.0, 0.0), "material.stiffness": 0.8}
PLASTIC_PARAMS = {"material.yield": 0.0, "material.flow_rate": 10.0, "material.hardening": 0.05}
FRACTURE_PARAMS = {"fracture.enabled": True, "fracture.toughness": 0.12}
INITIAL_STRETCH = (1.04, 0.99, 0.99)


def default_sizes(device: str) -> tuple[int, ...]:
    return CUDA_SIZES if device.startswith("cuda") else CPU_SIZES


def fit_exponent(particles, ms) -> float:
    """Slope of log(ms) against log(particles) (NaN with fewer than two distinct sizes)."""
    n, t = np.asarray(particles, np.float64), np.asarray(ms, np.float64)
    ok = (n > 0) & (t > 0) & np.isfinite(t)
    if len(np.unique(n[ok])) < 2:
        return math.nan
    return float(np.polyfit(np.log(n[ok]), np.log(t[ok]), 1)[0])


def run_scale(device: str, sizes, *, steps: int, warmup: int, plastic: bool = False, fracture: bool = False,
              particles_per_cluster: float = 200.0, budget_s: float = 20.0) -> dict:
    """Time each size; at most `steps` timed steps, fewer once `budget_s` [s] is spent on one size."""
    params = dict(BASE_PARAMS)
    if plastic:
        params.update(PLASTIC_PARAMS)
    if fracture:
        params.update(FRACTURE_PARAMS)
    rows = []
    for n in sizes:
        t0 = time.perf_counter()
        scene = synthetic_scene(int(n), particles_per_cluster=particles_per_cluster)
        scene.initial_stretch = INITIAL_STRETCH
        sim, _notes = build_simulation(scene, device, params)
        setup_s = time.perf_counter() - t0
        for _ in range(int(warmup)):
            sim.step()
        s = summarize(time_calls(sim.step, sim.device, steps, budget_s=budget_s))
        rows.append({
            "requested": int(n), "particles": sim.particle_count, "clusters": sim.cluster_count,
            "memberships": int(sim.state.topology.membership_count), "setup_s": setup_s, "step": s,
            "particle_steps_per_second": sim.particle_count / (1e-3 * s["median_ms"]),
        })
        print(f"# {sim.particle_count} particles: {s['median_ms']:.3f} ms/step ({s['count']} steps)", flush=True)
        del sim
    ns = [r["particles"] for r in rows]
    ms = [r["step"]["median_ms"] for r in rows]
    half = len(rows) // 2
    return {
        "device": device, "params": params, "initial_stretch": INITIAL_STRETCH,
        "particles_per_cluster_target": particles_per_cluster, "rows": rows,
        "exponent_all": fit_exponent(ns, ms),
        "exponent_upper_half": fit_exponent(ns[half:], ms[half:]) if len(rows) >= 4 else math.nan,
    }


def scale_text(r: dict) -> str:
    from .report import table

    rows = [[x["particles"], x["clusters"], x["particles"] / max(x["clusters"], 1), x["memberships"],
             x["step"]["median_ms"], x["step"]["p5_ms"], x["step"]["p95_ms"], x["particle_steps_per_second"],
             x["step"]["count"]] for x in r["rows"]]
    out = table(["particles", "clusters", "p/cluster", "memberships", "ms/step median", "p5", "p95",
                 "particle-steps/s", "steps"], rows)
    return out + (f"\ncost growth exponent (ms ~ N^b): b = {r['exponent_all']:.3f} over all sizes, "
                  f"{r['exponent_upper_half']:.3f} over the larger half")


def plot_scale(r: dict, path: str, title: str = "") -> None:
    """Log-log plot of ms per step against particles, with a linear-growth guide."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = np.array([x["particles"] for x in r["rows"]], np.float64)
    med = np.array([x["step"]["median_ms"] for x in r["rows"]])
    lo = np.array([x["step"]["p5_ms"] for x in r["rows"]])
    hi = np.array([x["step"]["p95_ms"] for x in r["rows"]])
    fig, ax = plt.subplots(figsize=(6.4, 4.4), dpi=120)
    ax.errorbar(ns, med, yerr=[med - lo, hi - med], fmt="o-", capsize=3, label=f"{r['device']}: median (p5-p95)")
    ax.plot(ns, med[0] * ns / ns[0], "--", color="gray", label="linear growth from the smallest size")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("particles")
    ax.set_ylabel("ms per step")
    ax.set_title(title or f"synthetic bars, ~{r['particles_per_cluster_target']:.0f} particles/cluster; "
                 f"b = {r['exponent_all']:.2f}", fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
