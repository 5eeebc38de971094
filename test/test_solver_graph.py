"""A captured step replays exactly what the eager step does.

`Solver.step` captures the device part of a step once into a graph and replays it (a CUDA
graph on GPUs; Warp's native replay of recorded launches on the CPU), re-capturing after
topology or parameter changes. Here a graph-replayed simulation and an eager one
(`use_graph = False`) run side by side through collisions (the conditional contact pass),
fracture (re-captures after every split, capacity growth) and plastic flow.
"""

import warnings

import numpy as np
import pytest

from test_fracture import DEVICES, pulled_bar
from test_interactions import two_boxes


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", ["collisions", "fracture"])
def test_graph_replay_matches_eager_steps(device, case):
    def build():
        if case == "collisions":
            return two_boxes(device, gap=0.3)[0]
        return pulled_bar(device, 0.1, plastic=True)

    replayed, eager = build(), build()
    eager.solver.use_graph = False
    captured = 0
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="graph capture failed")
        for _ in range(45):
            ea, eb = replayed.step().fractures, eager.step().fractures
            assert [(e.step, e.cluster, e.new_cluster) for e in ea] == [(e.step, e.cluster, e.new_cluster) for e in eb]
            captured += replayed.solver._graph is not None
    assert replayed.solver.use_graph and captured > 30  # the steps really were replayed
    assert replayed.particle_count == eager.particle_count
    xa, xb = replayed.positions(), eager.positions()
    if device == "cpu":
        np.testing.assert_array_equal(xa, xb)
    else:
        np.testing.assert_allclose(xa, xb, atol=1e-5)
    if case == "collisions":
        assert replayed.solver.collisions.near_count.numpy()[0] > 0  # the contact pass ran
    else:
        assert replayed.solver.fragment_count >= 2


@pytest.mark.parametrize("device", DEVICES)
def test_strain_limiting_stops_early_only_when_nothing_binds(device):
    """The per-iteration binding counts: zero for a body at rest (its later iterations are
    skipped), non-zero once the body is stretched beyond the limit, and then the limit is
    enforced (the stretch is pulled back)."""
    from factories import box_scene

    from csm_ros.solver import Simulation, scene_params

    scene = box_scene(size=(0.6, 0.2, 0.2), spacing=0.05, n_clusters=4, seed=1)
    over = {"solver.device": device, "solver.gravity": (0.0, 0.0, 0.0), "solver.constraint_iterations": 4,
            "material.max_stretch": 0.1, "material.stiffness": 0.1}
    sim = Simulation(scene, scene_params(scene, overrides=over))
    sim.step()
    assert not sim.solver._strain_binding.numpy()[:4].any()
    x = sim.positions()
    q = np.zeros((sim.model.particle_capacity, 3), np.float32)
    q[: len(x)] = x * np.array([1.6, 1.0, 1.0], np.float32)  # 60 % stretch along x
    sim.state.particle_q.assign(q)
    length_before = np.ptp(q[: len(x), 0])
    sim.step()
    binding = sim.solver._strain_binding.numpy()[:4]
    assert binding[0] > 0
    assert np.ptp(sim.positions()[:, 0]) < length_before - 0.05  # pulled back toward the limit


def test_capture_waits_until_nothing_changes():
    """A step is captured only after CAPTURE_AFTER_STEPS unchanged steps, and again after every
    change, so a scene that fractures every step never pays a capture per step."""
    from factories import box_scene

    from csm_ros.solver import Simulation, scene_params
    from csm_ros.solver.solver import CAPTURE_AFTER_STEPS

    scene = box_scene(size=(0.4, 0.2, 0.2), spacing=0.05, n_clusters=3, seed=1)
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu"}))
    captured, launches = [], []
    for k in range(2 * CAPTURE_AFTER_STEPS + 3):
        if k == CAPTURE_AFTER_STEPS + 2:
            sim.set_params(sim.params)  # a parameter change invalidates the graph
        launches.append(sim.step().launch)
        captured.append(sim.solver._graph is not None)
    n = CAPTURE_AFTER_STEPS
    assert captured[:n] == [False] * n and captured[n]  # eager until then, then replayed
    assert captured[n + 2:2 * n + 2] == [False] * n and captured[2 * n + 2]
    # the step report says how each step ran
    assert launches == ["eager"] * n + ["capture", "graph"] + ["eager"] * n + ["capture"]


def test_run_if_on_the_cpu_skips_only_when_the_count_is_zero():
    import warp as wp

    from csm_ros.solver.conditional import run_if

    calls = []
    flag = wp.zeros(1, dtype=int, device="cpu")
    run_if(flag, lambda: calls.append("zero"))
    flag.fill_(3)
    run_if(flag, lambda: calls.append("three"))
    assert calls == ["three"]


def test_a_graph_that_cannot_launch_falls_back_to_eager_steps(monkeypatch):
    """If the captured graph fails at its first launch (CUDA instantiates it there), the step
    warns, runs eagerly instead and keeps stepping without a graph: nothing ran twice, nothing
    was lost (same positions as a simulation that never used a graph)."""
    import warp as wp

    from csm_ros.solver.solver import CAPTURE_AFTER_STEPS

    replayed, eager = two_boxes("cpu", gap=0.3)[0], two_boxes("cpu", gap=0.3)[0]
    eager.solver.use_graph = False

    def refuse(graph, *args, **kwargs):
        raise RuntimeError("Graph creation error: invalid argument")

    monkeypatch.setattr(wp, "capture_launch", refuse)
    launches = []
    with pytest.warns(RuntimeWarning, match="graph capture failed"):
        for _ in range(CAPTURE_AFTER_STEPS + 4):
            launches.append(replayed.step().launch)
            eager.step()
    assert launches == ["eager"] * len(launches) and not replayed.solver.use_graph
    np.testing.assert_array_equal(replayed.positions(), eager.positions())
