"""Per-step speed of one scene on one device, its per-stage breakdown, and the cpu/cuda ratio.

Timed steps are bracketed by device synchronisation, so on CUDA a step's time includes its
kernels (one graph launch) and any host work of fracture, not only the submission. The
per-stage breakdown comes from a separate pass of ``Simulation.step(profile=True)``, which
synchronises around every stage (and skips the CUDA graph), so its total is larger than an
unprofiled step; its shares are what it is for.

Free-running mode (``--free-running``): another simulation of the scene (made, timed and
dropped before the synchronised one), warmed up alike, runs the same number of steps with no synchronisation and no report read between them - the way a
loop that only steps runs - timed as one span from a synchronised start to a synchronised end;
its ms per step against the synchronised mean is what the host's running ahead of the device
(`solver/step/mirror.py`) gains.
"""

from __future__ import annotations

import time
import warnings

from csm_ros.runner import heap

from .scene_source import load_bench_scene
from .timing import interleaved, summarize, synchronize, time_calls


def build_simulation(scene, device: str, overrides: dict | None = None, *, force_all_stages: bool = False):
    """(Simulation, notes): the scene on `device` with parameter `overrides` (dotted names);
    notes are the warnings raised while building (e.g. interactions not simulated yet)."""
    from csm_ros.solver import Simulation, scene_params

    over = {"solver.device": device, **dict(overrides or {})}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        cls = all_stages_simulation() if force_all_stages else Simulation
        sim = cls(scene, scene_params(scene, overrides=over))
    return sim, sorted({str(w.message) for w in caught})


def all_stages_simulation():
    """A `Simulation` whose solver runs every stage whatever the scene needs (to measure what
    pruning saves); a benchmark-only subclass, so the solver's API has no such switch."""
    from csm_ros.solver import Simulation, Solver

    class AllStagesSolver(Solver):
        ALL_STAGES = True

    class AllStagesSimulation(Simulation):
        SOLVER = AllStagesSolver

    return AllStagesSimulation


def alternating_variants(scene, device: str, variants: dict, *, steps: int, warmup: int, block: int):
    """Build one simulation per variant, warm each up, then time them in alternating blocks of
    `block` steps (a shared machine's drift hits all alike), about `steps` timed steps each.

    variants: name -> {"overrides": dict, "force_all_stages": bool, "use_graph": bool} (all
    optional). Returns (simulations by name, step statistics by name, build notes)."""
    sims, notes = {}, set()
    for name, v in variants.items():
        sim, more = build_simulation(scene, device, v.get("overrides"), force_all_stages=v.get("force_all_stages", False))
        sim.solver.use_graph = v.get("use_graph", True)
        notes |= set(more)
        for _ in range(int(warmup)):
            sim.step()
        sims[name] = sim
    heap.settle()  # (as the node does after a capture: no full collection inside the timed steps)
    rounds = max(1, -(-int(steps) // int(block)))
    first = next(iter(sims.values()))
    samples = interleaved({k: s.step for k, s in sims.items()}, first.device, rounds, block)
    return sims, {k: summarize(v) for k, v in samples.items()}, sorted(notes)


class FractureCounter:
    """Steps a simulation, counts the fracture events of the steps it ran and records each
    step's kind: how it launched (`StepReport.launch`), "+fracture" when it split clusters;
    `record_work` (called after a step, outside its timing) adds what the step's last substep
    had to do (`Solver.last_substep_work`). Reading a step's fractures waits for the step (on a
    GPU), so every timed step includes its device time."""

    def __init__(self, sim):
        self.sim = sim
        self.fractures = 0
        self.kinds: list[str] = []
        self.work: list[str] = []
        self.events: list[int] = []  # fracture events of each step
        self.grew: list[bool] = []  # whether the step grew the buffers

    def step(self):
        caps = self.sim.model.capacities
        report = self.sim.step()
        self.fractures += len(report.fractures)
        self.kinds.append(report.launch + ("+fracture" if report.fractures else ""))
        self.events.append(len(report.fractures))
        self.grew.append(self.sim.model.capacities != caps)
        return report

    def slowest(self, samples: list[float], count: int = 5) -> list[dict]:
        """The `count` slowest of the timed steps (`samples` [ms], in the order stepped): index,
        ms, kind, work, fracture events, growth."""
        order = sorted(range(len(samples)), key=lambda i: -samples[i])[:count]
        return [{"index": i, "ms": samples[i], "kind": self.kinds[i], "work": self.work[i] if i < len(self.work) else "",
                 "events": self.events[i], "grew": self.grew[i]} for i in order]

    def record_work(self) -> None:
        w = self.sim.solver.last_substep_work()
        parts = [f"limit binds in {w['strain_iterations']} iteration(s)" if w["strain_iterations"] else "limit idle"]
        if w["contacts"]:
            parts.append("contacts")
        self.work.append(", ".join(parts))


def by_kind(samples: list[float], kinds: list[str]) -> dict:
    """Step statistics per step kind (`FractureCounter.kinds`, in the order of `samples`)."""
    groups: dict[str, list[float]] = {}
    for ms, kind in zip(samples, kinds):
        groups.setdefault(kind, []).append(ms)
    return {k: summarize(v) for k, v in sorted(groups.items(), key=lambda kv: -len(kv[1]))}


def profile_stages(sim, steps: int) -> dict:
    """Median per-stage time [ms] over `steps` profiled steps, their median total and the
    fractures those steps produced."""
    per_stage: dict[str, list[float]] = {}
    totals, fractures = [], 0
    for _ in range(int(steps)):
        report = sim.step(profile=True)
        fractures += len(report.fractures)
        for name, ms in report.timings.items():
            per_stage.setdefault(name, []).append(float(ms))
        totals.append(float(sum(report.timings.values())))
    stages = {name: summarize(v)["median_ms"] for name, v in per_stage.items()}
    return {"steps": int(steps), "stage_median_ms": stages, "total_median_ms": summarize(totals)["median_ms"],
            "fractures": fractures}


def measure_free_running(scene, device: str, *, steps: int, warmup: int = 10, overrides: dict | None = None) -> dict:
    """`steps` steps of a fresh simulation of `scene` (after `warmup`), nothing read and nothing
    synchronised between them: {"steps", "total_ms", "ms_per_step", "fractures" (resolved after
    the span), "throttle_waits" (waits for the device to catch up, `mirror.MAX_LEAD`), "waits"
    (waits for a step's row: 0 in a loop that reads nothing), "launches" (launch kinds)}."""
    sim, _ = build_simulation(scene, device, overrides)
    for _ in range(int(warmup)):
        sim.step()
    heap.settle()
    mirror = sim.solver.mirror
    throttle0, waits0 = mirror.throttle_waits, mirror.waits
    reports = []
    synchronize(sim.device)
    t = time.perf_counter()
    for _ in range(int(steps)):
        reports.append(sim.step())
    synchronize(sim.device)
    total = 1e3 * (time.perf_counter() - t)
    launches: dict[str, int] = {}
    for r in reports:
        launches[r.launch] = launches.get(r.launch, 0) + 1
    return {"steps": int(steps), "total_ms": total, "ms_per_step": total / max(1, int(steps)),
            "throttle_waits": mirror.throttle_waits - throttle0, "waits": mirror.waits - waits0,
            "fractures": sum(len(r.fractures) for r in reports), "launches": launches}


def measure_speed(scene, device: str, *, steps: int, warmup: int = 10, profile_steps: int = 0,
                  overrides: dict | None = None, budget_s: float = float("inf"), source: str = "",
                  free_running: bool = False) -> dict:
    """Time `steps` steps of `scene` on `device` after `warmup` untimed ones (which also
    compile kernels and capture the CUDA graph). Counts are live particles and clusters."""
    # free-running first, on a simulation of its own that is gone before the timed one is made
    free = measure_free_running(scene, device, steps=steps, warmup=warmup, overrides=overrides) if free_running else None
    t0 = time.perf_counter()
    sim, notes = build_simulation(scene, device, overrides)
    setup_s = time.perf_counter() - t0
    before = {"particles": sim.particle_count, "clusters": sim.cluster_count}
    counter = FractureCounter(sim)
    for _ in range(int(warmup)):
        counter.step()
    heap.settle()
    warm_fractures, counter.fractures = counter.fractures, 0
    counter.kinds, counter.events, counter.grew = [], [], []
    samples = time_calls(counter.step, sim.device, steps, budget_s=budget_s, after=counter.record_work)
    replayed = [(ms, w) for ms, k, w in zip(samples, counter.kinds, counter.work) if k == "graph"]
    result = {
        "scene": scene.name,
        "source": source or scene.source or scene.name,
        "device": sim.device,
        "stages": list(sim.solver.pipeline.stages),
        "setup_s": setup_s,
        "warmup_steps": int(warmup),
        "timed_steps": len(samples),
        "step": summarize(samples),
        "step_by_kind": by_kind(samples, counter.kinds),
        "replayed_by_work": by_kind([ms for ms, _ in replayed], [w for _, w in replayed]),
        "slowest_steps": counter.slowest(samples),
        "steps_per_second": 1e3 / summarize(samples)["median_ms"] if samples else 0.0,
        "particles_before": before["particles"],
        "clusters_before": before["clusters"],
        "particles_after": sim.particle_count,
        "clusters_after": sim.cluster_count,
        "memberships_after": int(getattr(sim.model, "membership_count", 0)),
        "fractures_warmup": warm_fractures,
        "fractures_timed": counter.fractures,
        "sim_time_s": float(sim.time),
        "notes": notes,
    }
    if free is not None:
        free["synchronised_over_free"] = result["step"]["mean_ms"] / free["ms_per_step"] if free["ms_per_step"] else 0.0
        result["free_running"] = free
    if profile_steps:
        result["profile"] = profile_stages(sim, profile_steps)
        result["particles_after_profile"] = sim.particle_count
        result["clusters_after_profile"] = sim.cluster_count
    return result


def run_speed(scene_name: str, device: str, *, steps: int, warmup: int, profile_steps: int,
              overrides: dict | None = None, free_running: bool = False) -> dict:
    scene, load_notes = load_bench_scene(scene_name)
    result = measure_speed(scene, device, steps=steps, warmup=warmup, profile_steps=profile_steps,
                           overrides=overrides, source=scene_name, free_running=free_running)
    result["notes"] = sorted(set(load_notes) | set(result["notes"]))
    return result


def speed_text(r: dict) -> str:
    from .report import table

    s = r["step"]
    lines = [table(
        ["scene", "device", "particles", "clusters", "ms/step mean", "median", "p99", "max", "steps/s", "timed",
         "fractures"],
        [[r["scene"], r["device"], f"{r['particles_before']} -> {r['particles_after']}",
          f"{r['clusters_before']} -> {r['clusters_after']}", s["mean_ms"], s["median_ms"], s.get("p99_ms"),
          s["max_ms"], r["steps_per_second"], r["timed_steps"], r["fractures_timed"]]])]
    lines.append(f"stages: {', '.join(r['stages'])}   setup {r['setup_s']:.2f} s   "
                 f"fractures in {r['warmup_steps']} warm-up steps: {r['fractures_warmup']}")
    groups = [("step_by_kind", "kind", "timed steps by kind (graph: replayed; capture: captured and launched; eager: "
               "kernel by kernel, the steps after a change; +fracture: the step split clusters):"),
              ("replayed_by_work", "work", "replayed steps by what their last substep had to do (strain-limiting "
               "iterations where the limit bound; whether the contact pass ran):")]
    for key, label, title in groups:
        if r.get(key):
            lines.append("\n" + title)
            lines.append(table([label, "steps", "ms mean", "median", "p99", "max"],
                               [[k, v["count"], v["mean_ms"], v["median_ms"], v.get("p99_ms"), v["max_ms"]]
                                for k, v in r[key].items()]))
    if r.get("slowest_steps"):
        lines.append("\nslowest timed steps:")
        lines.append(table(["step", "ms", "kind", "work", "fracture events", "buffers grew"],
                           [[w["index"], w["ms"], w["kind"], w["work"], w["events"], "yes" if w["grew"] else "no"]
                            for w in r["slowest_steps"]]))
    free = r.get("free_running")
    if free:
        lines.append(f"\nfree-running (its own run, before the synchronised one; nothing read or synchronised between steps): {free['steps']} steps "
                     f"in {free['total_ms']:.2f} ms, {free['ms_per_step']:.4f} ms/step; synchronised mean / "
                     f"free-running = {free['synchronised_over_free']:.2f}x; waits for the device to catch up: "
                     f"{free['throttle_waits']}, for a step's row: {free['waits']}; fractures {free['fractures']}")
    prof = r.get("profile")
    if prof:
        total = prof["total_median_ms"] or float("nan")
        rows = [[name, ms, 100.0 * ms / total] for name, ms in
                sorted(prof["stage_median_ms"].items(), key=lambda kv: -kv[1])]
        rows.append(["(sum, profiled)", total, 100.0])
        lines.append(f"\nper-stage breakdown (separate profiled pass of {prof['steps']} steps, "
                     "synchronised per stage; medians):")
        lines.append(table(["stage", "ms", "%"], rows))
    for n in r.get("notes", []):
        lines.append(f"note: {n}")
    return "\n".join(lines)


def run_compare(scene_name: str, *, steps: int, warmup: int, cuda_device: str = "cuda:0") -> dict:
    """The same scene on cpu and `cuda_device`; ratio = cpu median / cuda median."""
    from .provenance import cuda_available

    if not cuda_available():
        return {"scene": scene_name, "cuda_available": False, "runs": [], "ratio_cpu_over_cuda": None}
    runs = [run_speed(scene_name, d, steps=steps, warmup=warmup, profile_steps=0) for d in ("cpu", cuda_device)]
    ratio = runs[0]["step"]["median_ms"] / runs[1]["step"]["median_ms"]
    return {"scene": scene_name, "cuda_available": True, "runs": runs, "ratio_cpu_over_cuda": ratio}


def compare_text(r: dict) -> str:
    from .report import table

    if not r["cuda_available"]:
        return "no CUDA device available: compare needs cpu and cuda; nothing compared"
    rows = [[x["device"], x["particles_before"], x["clusters_before"], x["step"]["median_ms"], x["step"]["p5_ms"],
             x["step"]["p95_ms"], x["fractures_timed"]] for x in r["runs"]]
    return (table(["device", "particles", "clusters", "ms/step median", "p5", "p95", "fractures"], rows)
            + f"\ncpu / cuda = {r['ratio_cpu_over_cuda']:.2f}x")
