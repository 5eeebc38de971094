"""The launch sequence of a step (what its CUDA graph records, counted on the CPU by
`csm_ros.bench.launches`): structural bounds, not timings (issue 21: on a GPU a step costs
what its launches cost). Strain limiting takes its GPU form here on every device
(`StrainLimit.fused`); the CPU's own form is counted apart."""

import pytest
import warp as wp

from csm_ros.bench.launches import count_step_operations
from csm_ros.bench.speed import build_simulation, load_bench_scene
from csm_ros.solver.step.substep import StrainLimit

wp.init()
DEVICES = ["cpu"] + [f"cuda:{i}" for i in range(min(1, wp.get_cuda_device_count()))]

#: Kernel launches per step of the bundled elastic bar (1 substep, 8 strain-limiting
#: iterations): matching, goals, 8 + 1 strain limiting, finish, clock, health, mirror row.
BAR_LAUNCHES = 15


@pytest.fixture(autouse=True)
def gpu_form(monkeypatch):
    monkeypatch.setattr(StrainLimit, "fused", True)


def _bar(overrides=None, device="cpu"):
    scene, _ = load_bench_scene("bar")
    sim, _ = build_simulation(scene, device, overrides)
    for _ in range(3):
        sim.step()
    return sim


@pytest.mark.parametrize("device", DEVICES)
def test_elastic_bar_step_launches_at_most_the_stated_number(device):
    """On CUDA the same count as on the CPU: the sequence the step's graph records."""
    sim = _bar(device=device)
    (count,) = count_step_operations(sim, 1)
    assert int(sim.params.solver_constraint_iterations) == 8
    assert count.kinds["launch"] <= BAR_LAUNCHES, dict(count.kernels)
    assert count.total() <= BAR_LAUNCHES + 1, dict(count.kinds)  # (+ the mirror row's copy)


@pytest.mark.parametrize("iterations", [1, 2, 5])
def test_strain_limiting_takes_one_launch_per_iteration_and_one_more(iterations):
    """n iterations: n cluster launches (from the second on, each with the particle part of
    the iteration before) and the finishing pass, whether or not the limit binds (on CUDA they
    launch unconditionally)."""
    sim = _bar({"solver.constraint_iterations": iterations})
    (count,) = count_step_operations(sim, 1)
    k = count.kernels
    limit = sum(n for name, n in k.items() if name.startswith("strain_limit"))
    assert limit == iterations + 1, dict(k)
    assert sum(n for name, n in k.items() if name.startswith("strain_limit_iteration")) == iterations


@pytest.mark.parametrize("iterations", [1, 3])
def test_the_cpu_form_takes_two_launches_per_iteration(iterations, monkeypatch):
    """The CPU's form: each iteration's cluster part, then its particle part (once per particle,
    not once per membership; `strain_limit_finish`, or `strain_limit_touched` in a sparse
    iteration), and one launch after iteration 0 (`strain_limit_hint`)."""
    monkeypatch.setattr(StrainLimit, "fused", False)
    sim = _bar({"solver.constraint_iterations": iterations})
    (count,) = count_step_operations(sim, 1)
    k = count.kernels
    assert sum(n for name, n in k.items() if name.startswith("strain_limit_iteration")) == iterations, dict(k)
    particle_parts = ("strain_limit_finish", "strain_limit_touched")
    assert sum(n for name, n in k.items() if name.startswith(particle_parts)) == iterations, dict(k)
    assert sum(n for name, n in k.items() if name.startswith("strain_limit_hint")) == 1, dict(k)


def test_counting_leaves_the_trajectory_alone():
    """The counted (eager) steps give the same state as replayed ones: a counter that changed
    what it counts would count something else."""
    import numpy as np

    a, b = _bar(), _bar()
    count_step_operations(a, 2)
    for _ in range(2):
        b.step()
    for _ in range(3):  # (a captures its graph again)
        a.step()
        b.step()
    assert np.array_equal(a.positions(), b.positions())
