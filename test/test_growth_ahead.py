"""Buffer growth ahead of need (`Solver._grow_if_due`, `GROW_AT`): the buffers grow while a live
count passes a fraction of its capacity, so no split ever waits for room; the growth follows a
step's launch and the next step captures the new graph, so no step runs eagerly for it (and
with `Simulation.prepare_step` called between steps, as the node does, no step pays either)."""

import pytest

from test_fracture import DEVICES, pulled_bar

from csm_ros.solver.data import model as model_module
from csm_ros.solver.kernels import topology_change as tk
from csm_ros.solver.step.solver import GROW_AT


SHIPPED_CPU_CLUSTER_HEADROOM = model_module.CPU_CLUSTER_HEADROOM
SHIPPED_CPU_PARTICLE_HEADROOM = model_module.CPU_PARTICLE_HEADROOM


@pytest.fixture(autouse=True)
def small_cluster_buffers(monkeypatch):
    """The buffers start at 1.5x the scene's rows here (the CPU's and a GPU's fracture spares
    off), so they grow."""
    monkeypatch.setattr(model_module, "CPU_CLUSTER_HEADROOM", model_module.CAPACITY_HEADROOM)
    monkeypatch.setattr(model_module, "CPU_PARTICLE_HEADROOM", model_module.CAPACITY_HEADROOM)
    monkeypatch.setattr(model_module, "GPU_SPARE_PARTICLES", 0)
    monkeypatch.setattr(model_module, "GPU_SPARE_CLUSTERS", 0)


def run(sim, steps, prepare):
    out = []
    for _ in range(steps):
        caps = sim.model.capacities
        report = sim.step()
        counters = sim.solver.fracture.result(report.step)["counters"]
        if prepare:
            sim.prepare_step()
        out.append({"launch": report.launch, "grew": sim.model.capacities != caps, "caps": caps,
                    "need": int(counters[tk.NEED_PARTICLES]) + int(counters[tk.NEED_CLUSTERS]),
                    "live": (int(counters[tk.LIVE_PARTICLES]), int(counters[tk.LIVE_CLUSTERS]),
                             int(counters[tk.LIVE_MEMBERS])), "fractures": len(report.fractures)})
    return out


@pytest.mark.parametrize("device", DEVICES)
def test_capacity_grows_before_a_split_needs_it(device):
    sim = pulled_bar(device, 0.05)
    steps = run(sim, 60, prepare=False)
    assert sim.solver.fracture.grown >= 3 and sum(s["fractures"] for s in steps) > 40
    assert all(s["need"] == 0 for s in steps), "a split waited for room"
    for s in steps:  # every step ran within its capacities, with room to spare but at growth
        assert all(n <= cap for n, cap in zip(s["live"], sim.model.capacities))
    for i, s in enumerate(steps[:-1]):
        if s["grew"]:  # grown before its launch: the step captured the new graph
            assert s["launch"] == "capture", i
    captures = [i for i, s in enumerate(steps) if s["launch"] == "capture"]
    assert len(captures) <= sim.solver.fracture.grown + 1  # the first, then one per growth
    assert "eager" not in {s["launch"] for s in steps[2:]}  # (no step runs eagerly for a growth)
    assert sum(s["launch"] == "graph" for s in steps) >= 50


@pytest.mark.parametrize("device", DEVICES)
def test_growth_and_capture_between_steps_cost_no_step(device):
    """With `prepare_step` after every step (the node calls it while it waits for the next
    frame) every step after the first graph is a replay: growth and capture happen between."""
    sim = pulled_bar(device, 0.05)
    steps = run(sim, 60, prepare=True)
    first = next(i for i, s in enumerate(steps) if s["launch"] == "graph")
    assert first <= 3
    assert {s["launch"] for s in steps[first:]} == {"graph"}
    assert sim.solver.fracture.grown >= 3 and all(s["need"] == 0 for s in steps)
    # the growth kept ahead: every live count stayed within GROW_AT of the capacity in force
    # before the step, but for the step that grew (at most one step's splits past it)
    assert all(s["grew"] or all(n <= GROW_AT * cap + 8 for n, cap in zip(s["live"], s["caps"])) for s in steps)


def test_cpu_cluster_buffers_start_at_their_cap_and_never_grow(monkeypatch):
    """On the CPU the cluster buffers start at `CAPACITY_CAP` times the scene's clusters (a CPU
    pass covers live rows only, and a growth costs a capture): the fracturing bar that grows
    them three times with the GPU's head-room grows none of them."""
    monkeypatch.setattr(model_module, "CPU_CLUSTER_HEADROOM", SHIPPED_CPU_CLUSTER_HEADROOM)
    sim = pulled_bar("cpu", 0.05)
    clusters = sim.model.cluster_capacity
    assert clusters >= model_module.CAPACITY_CAP * sim.model.initial_counts[1]
    steps = run(sim, 60, prepare=False)
    assert sum(s["fractures"] for s in steps) > 40 and all(s["need"] == 0 for s in steps)
    assert sim.model.cluster_capacity == clusters


def test_cpu_particle_buffers_leave_the_ball_room_to_shatter(monkeypatch):
    """On the CPU the particle buffers start at `CPU_PARTICLE_HEADROOM` (3x) the scene's
    particles: the fracturing ball, whose outlier clones and fragment duplicates pass 1.5x its
    particles within about 60 steps (past `GROW_AT` of a 2x head-room, where it grew and
    captured the step again), shatters through 90 steps without a growth, so without a capture
    after the first, and on as many host threads as before it shattered."""
    from csm_ros.bench.scene_source import load_bench_scene
    from csm_ros.bench.speed import build_simulation

    monkeypatch.setattr(model_module, "CPU_CLUSTER_HEADROOM", SHIPPED_CPU_CLUSTER_HEADROOM)
    monkeypatch.setattr(model_module, "CPU_PARTICLE_HEADROOM", SHIPPED_CPU_PARTICLE_HEADROOM)
    scene, _ = load_bench_scene("fracturing_ball")
    sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 4})
    assert sim.model.particle_capacity >= SHIPPED_CPU_PARTICLE_HEADROOM * sim.particle_count
    caps, threads = sim.model.capacities, sim.solver.cpu_threads_for()
    reports = [sim.step() for _ in range(90)]
    assert sum(len(r.fractures) for r in reports) > 0
    assert sim.particle_count > GROW_AT * 2.0 * sim.model.initial_counts[0], "the ball no longer needs the room"
    assert sim.model.capacities == caps and sim.solver.fracture.grown == 0
    assert [r.launch for r in reports].count("capture") == 1
    assert sim.solver.cpu_threads_for() == threads


def test_initial_capacities_leave_small_fracture_scenes_room_on_a_gpu(monkeypatch):
    """The initial head-room (`model.initial_capacities`): on the CPU 3x the particles and the
    cluster cap; on a GPU 1.5x, and for a scene that can fracture at least the GPU spares
    beyond its counts (the bundled fracture scenes' peaks: 1.9x the twisting bar's particles,
    7.1x the fracturing ball's clusters, then fit below `GROW_AT`), while a large scene keeps
    1.5x; memberships 1.5x everywhere."""
    monkeypatch.undo()  # (the shipped head-room)
    cap = model_module.initial_capacities
    bar, ball, big = (5317, 50, 16855), (5098, 30, 10984), (1_000_000, 10_000, 3_000_000)
    assert cap(bar, cpu=False, fracture=False) == (7976, 75, 25283)
    n, c, m = cap(bar, cpu=False, fracture=True)
    assert GROW_AT * n > 1.92 * bar[0] and m == 25283
    n, c, m = cap(ball, cpu=False, fracture=True)
    assert GROW_AT * c > 7.13 * ball[1] and GROW_AT * n > 1.61 * ball[0]
    assert cap(big, cpu=False, fracture=True) == (1_500_000, 15_000, 4_500_000)
    assert cap(bar, cpu=True, fracture=False) == cap(bar, cpu=True, fracture=True)
    assert cap(bar, cpu=True, fracture=True)[:2] == (3 * 5317, 8 * 50)


@pytest.mark.parametrize("device", DEVICES)
def test_a_fracture_scene_gets_the_fracture_head_room(device, monkeypatch):
    """`Simulation` tells the model whether a body can fracture: the buffers of the pulled bar
    (fracture on) are `initial_capacities` of its counts with fracture, and without fracture
    those without (on a GPU they differ)."""
    monkeypatch.undo()  # (the shipped head-room)
    caps = {}
    for fracture in (True, False):
        m = pulled_bar(device, 0.1, **({} if fracture else {"fracture.enabled": False})).model
        caps[fracture] = m.capacities
        assert m.capacities == model_module.initial_capacities(m.initial_counts, device == "cpu", fracture)
    assert (caps[True] == caps[False]) == (device == "cpu")
