"""Device operations per step: the launch sequence a CUDA graph of the step records, counted
on any device (issue 21: the GPU step costs what its launches cost).

`count_step_operations` steps a simulation eagerly (no graph) with `wp.launch`,
`wp.launch_tiled`, `wp.copy`, ``array.zero_`` / ``fill_`` and the conditional nodes
(`wp.capture_if`, `wp.capture_while`) wrapped, counting only what `Solver._run_device_step`
issues (the captured part of a step). The ``graph_node=False`` bodies run unconditionally, as
on CUDA (`conditional.as_on_cuda`); a conditional node's body counts when its branch is taken,
as a device runs it. So on the CPU the counts are those of a CUDA step of the same state.
"""

from __future__ import annotations

from collections import Counter
from contextlib import contextmanager

import warp as wp

from csm_ros.solver.step import conditional

from .scene_source import load_bench_scene
from .speed import build_simulation

#: The kinds counted: kernel launches, memory copies, memsets (zero_/fill_), conditional nodes.
KINDS = ("launch", "copy", "memset", "conditional")


class OperationCount:
    """What one or more steps issued: totals per kind and launches per kernel name."""

    def __init__(self):
        self.kinds: Counter = Counter()
        self.kernels: Counter = Counter()
        self.active = False  # counting only inside the captured part of a step
        self._depth = 0  # nested wrapped calls (a memset that launches a kernel counts once)

    def add(self, kind: str, name: str = "") -> None:
        if self.active and self._depth == 0:
            self.kinds[kind] += 1
            if kind == "launch":
                self.kernels[name] += 1

    def total(self) -> int:
        return sum(self.kinds.values())


@contextmanager
def _counting(count: OperationCount):
    saved = {name: getattr(wp, name) for name in ("launch", "launch_tiled", "copy", "capture_if", "capture_while")}
    saved_array = {name: getattr(wp.array, name) for name in ("zero_", "fill_")}

    def wrap(kind, fn, name_of=None):
        def wrapped(*args, **kwargs):
            count.add(kind, name_of(args, kwargs) if name_of else "")
            count._depth += kind != "conditional"  # (a conditional's body is counted)
            try:
                return fn(*args, **kwargs)
            finally:
                count._depth -= kind != "conditional"
        return wrapped

    def kernel_name(args, kwargs):
        k = args[0] if args else kwargs.get("kernel")
        return getattr(k, "key", str(k))

    wp.launch = wrap("launch", saved["launch"], kernel_name)
    wp.launch_tiled = wrap("launch", saved["launch_tiled"], kernel_name)
    wp.copy = wrap("copy", saved["copy"])
    wp.capture_if = wrap("conditional", saved["capture_if"])
    wp.capture_while = wrap("conditional", saved["capture_while"])
    wp.array.zero_ = wrap("memset", saved_array["zero_"])
    wp.array.fill_ = wrap("memset", saved_array["fill_"])
    try:
        with conditional.as_on_cuda():
            yield count
    finally:
        for name, fn in saved.items():
            setattr(wp, name, fn)
        for name, fn in saved_array.items():
            setattr(wp.array, name, fn)


def count_step_operations(sim, steps: int = 1) -> list[OperationCount]:
    """The device operations of each of the next `steps` steps of `sim` (stepped eagerly,
    graphs off for these steps; its graph is captured again afterwards)."""
    solver = sim.solver
    run = solver._run_device_step
    use_graph = solver.use_graph
    counts: list[OperationCount] = []

    def counted(state, timings):
        counts[-1].active = True
        try:
            run(state, timings)
        finally:
            counts[-1].active = False

    solver._run_device_step = counted
    solver.use_graph = False  # (the graph dropped; captured again once it is back on)
    try:
        for _ in range(int(steps)):
            counts.append(OperationCount())
            with _counting(counts[-1]):
                sim.step()
    finally:
        del solver._run_device_step
        solver.use_graph = use_graph
    return counts


def run_launches(scene_name: str, device: str = "cpu", *, warmup: int = 20, steps: int = 3) -> dict:
    """Operations per step of `scene_name` after `warmup` steps: per kind (min/max over
    `steps` steps), per substep, and the launches per kernel of the last step."""
    scene, notes = load_bench_scene(scene_name)
    sim, more = build_simulation(scene, device)
    for _ in range(int(warmup)):
        sim.step()
    counts = count_step_operations(sim, steps)
    substeps = int(sim.params.solver_substeps)
    per_kind = {k: [c.kinds[k] for c in counts] for k in KINDS}
    return {"scene": scene.name, "device": sim.device, "substeps": substeps, "stages": list(sim.solver.pipeline.stages),
            "particles": sim.particle_count, "clusters": sim.cluster_count, "per_kind": per_kind,
            "total": [c.total() for c in counts], "launches_per_substep": [c.kinds["launch"] / substeps for c in counts],
            "kernels": dict(counts[-1].kernels.most_common()), "notes": sorted(set(notes) | set(more))}


def launches_text(r: dict) -> str:
    from .report import table

    rows = [[k, min(v), max(v)] for k, v in r["per_kind"].items()]
    rows.append(["all", min(r["total"]), max(r["total"])])
    lines = [f"scene {r['scene']} on {r['device']}: {r['particles']} particles, {r['clusters']} clusters, "
             f"{r['substeps']} substeps; stages: {', '.join(r['stages'])}",
             table(["device operations per step", "min", "max"], rows),
             f"kernel launches per substep: {min(r['launches_per_substep']):.1f}-{max(r['launches_per_substep']):.1f}",
             "\nlaunches per kernel (last step):",
             table(["kernel", "launches"], [[k, n] for k, n in r["kernels"].items()])]
    lines += [f"note: {n}" for n in r["notes"]]
    return "\n".join(lines)
