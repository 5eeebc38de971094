"""A captured step replays exactly what the eager step does.

`Solver.step` captures the device part of a step once into a graph and replays it (a CUDA
graph on GPUs; Warp's native replay of recorded launches on the CPU), re-capturing after
parameter changes and buffer reallocations; a fracture that fits the buffers keeps the graph
(the kernels launch over the capacities and read the live counts on the device). Here a
graph-replayed simulation and an eager one (`use_graph = False`) run side by side through
collisions (the conditional contact pass), fracture (splits, capacity growth) and plastic flow.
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
        assert replayed.solver.collisions.near_any.numpy()[0] > 0  # the contact pass ran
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
    change of what it records (here a structural parameter), so changes every step never cost
    a capture per step."""
    from factories import box_scene

    from csm_ros.solver import Simulation, scene_params
    from csm_ros.solver.step.solver import CAPTURE_AFTER_STEPS

    scene = box_scene(size=(0.4, 0.2, 0.2), spacing=0.05, n_clusters=3, seed=1)
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu"}))
    captured, launches = [], []
    for k in range(2 * CAPTURE_AFTER_STEPS + 3):
        if k == CAPTURE_AFTER_STEPS + 2:
            # a structural parameter invalidates the graph (another launch count)
            sim.update_params(**{"solver.constraint_iterations": int(sim.params.solver_constraint_iterations) + 1})
        launches.append(sim.step().launch)
        captured.append(sim.solver._graph is not None)
    n = CAPTURE_AFTER_STEPS
    assert captured[:n] == [False] * n and captured[n]  # eager until then, then replayed
    assert captured[n + 2:2 * n + 2] == [False] * n and captured[2 * n + 2]
    # the step report says how each step ran
    assert launches == ["eager"] * n + ["capture", "graph"] + ["eager"] * n + ["capture"]


#: Values of live parameters (`device_params.LIVE`) for `test_live_parameters_keep_the_graph_and_act_as_in_an_eager_step`.
LIVE_CHANGES = {"material.stiffness": 0.35, "material.damping": 0.12, "material.max_stretch": 0.04,
                "material.yield": 0.02, "material.flow_rate": 0.9, "material.hardening": 0.3,
                "material.rate_step": 1.0 / 90.0, "fracture.toughness": 0.03, "fracture.toughness_boost": 3.0,
                "fracture.toughness_falloff": 20.0, "fracture.delay_repeated": False, "solver.relaxation": 0.6,
                "solver.dt": 1.0 / 90.0, "solver.gravity": (0.0, -4.0, 1.0), "contact.friction": 0.1,
                "contact.restitution": 0.4}


#: Those of `LIVE_CHANGES` whose effect on the stretched, yielding bar below does not hinge on a
#: fracture or contact decision (which differs between CPUs in a chaotic run): their change
#: must show in the state on any CPU.
ALWAYS_ACTING = {"material.stiffness", "material.damping", "material.max_stretch", "material.yield",
                 "material.flow_rate", "material.hardening", "material.rate_step", "solver.relaxation", "solver.dt",
                 "solver.gravity"}


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("name", sorted(LIVE_CHANGES))
def test_live_parameters_keep_the_graph_and_act_as_in_an_eager_step(name, device, monkeypatch):
    """A change of a parameter the kernels read from the device rows keeps the captured step
    (no capture, no eager step after it), the rows the replayed step reads hold the new value,
    and on the CPU the replayed step ends bit for bit where a simulation stepped kernel by
    kernel with the same change ends (on a GPU the contacts between the fragments sum in no
    fixed order); a change of `ALWAYS_ACTING` shows in the state. (The buffers start with room
    for the bar's fractures, so no growth recaptures the step: on a GPU, at 1.5x, they grew
    within the first six steps.)"""
    from csm_ros.solver.data import model
    from csm_ros.solver.data.device_params import LIVE, step_row
    from csm_ros.solver.data.materials import body_params, material_rows

    monkeypatch.setattr(model, "CAPACITY_HEADROOM", 4.0)
    assert name in LIVE
    extra = {"fracture.toughness_boost": 1.0, "fracture.toughness_falloff": 10.0}
    sims = [pulled_bar(device, 0.05, speed=1.0, plastic=True, **extra) for _ in range(3)]
    sims[1].solver.use_graph = False  # (sims[2]: without the change)
    for sim in sims:
        for _ in range(6):
            sim.step()
    assert sims[0].solver._graph is not None
    for sim in sims[:2]:
        sim.update_params(**{name: LIVE_CHANGES[name]})
    launches = [sims[0].step().launch for _ in range(8)]
    for _ in range(8):
        sims[1].step()
        sims[2].step()
    assert launches[0] == "graph" and "eager" not in launches  # (a capture may follow a buffer growth)
    assert sims[0].params.get(name) == LIVE_CHANGES[name]
    dp = sims[0].solver.device_params
    np.testing.assert_allclose(dp.step.numpy()[0], step_row(sims[0].params), rtol=1e-6)
    np.testing.assert_allclose(dp.materials.numpy(), material_rows(body_params(sims[0].params, dp.overrides)),
                               rtol=1e-6)
    assert np.isfinite(sims[0].positions()).all()

    def plastic_state(sim):
        return sim.state.cluster_fp.numpy()[:sim.cluster_count]

    if name in ALWAYS_ACTING:
        changed = (sims[0].cluster_count != sims[2].cluster_count
                   or not np.array_equal(plastic_state(sims[0]), plastic_state(sims[2])))
        assert changed or not np.array_equal(sims[0].positions(), sims[2].positions())
    if device == "cpu":
        np.testing.assert_array_equal(plastic_state(sims[0]), plastic_state(sims[1]))
        np.testing.assert_array_equal(sims[0].positions(), sims[1].positions())
        np.testing.assert_array_equal(sims[0].velocities(), sims[1].velocities())


def test_run_if_on_the_cpu_skips_only_when_the_count_is_zero():
    import warp as wp

    from csm_ros.solver.step.conditional import run_if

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

    from csm_ros.solver.step.solver import CAPTURE_AFTER_STEPS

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


def test_a_fracture_keeps_the_graph_unless_the_buffers_grow():
    """A step that splits clusters replays the same graph as a quiet one (the topology change
    is part of it, behind device conditionals); only a reallocation (capacity growth, done
    before a step's launch, ahead of need) makes that step capture it again."""
    sim = pulled_bar("cpu", 0.03, speed=0.5)  # splits from the second step on
    kinds, fractured, grown = [], [], []
    for _ in range(45):
        caps = sim.model.capacities
        report = sim.step()
        kinds.append(report.launch)
        fractured.append(bool(report.fractures))
        grown.append(sim.model.capacities != caps)
    replayed = [k for k in range(len(kinds)) if fractured[k] and kinds[k] == "graph"]
    assert sum(fractured) >= 3 and len(replayed) >= 2
    for k in range(1, len(kinds)):  # a capture follows eager steps (a change) or grows, never a split alone
        if kinds[k] == "capture":
            assert kinds[k - 1] == "eager" or grown[k]


@pytest.mark.parametrize("case", ["collisions", "fracture"])
def test_rows_past_the_live_counts_are_never_read(case):
    """The kernels launch over the buffer capacities: garbage in the rows past the live
    particle and cluster counts (phantom particles on top of live ones, huge velocities, NaN
    plastic state) changes nothing."""
    def build():
        if case == "collisions":
            return two_boxes("cpu", gap=0.02)[0]
        return pulled_bar("cpu", 0.1, plastic=True)

    clean, dirty = build(), build()

    def poison(sim):
        m, st = sim.state.topology, sim.state
        n, c = m.particle_count, m.cluster_count
        q = st.particle_q.numpy()
        q[n:] = np.resize(q[:n], (len(q) - n, 3))  # phantoms on top of live particles
        st.particle_q.assign(q)
        qd = st.particle_qd.numpy()
        qd[n:] = 1e3
        st.particle_qd.assign(qd)
        for name, value in (("particle_radius", 0.1), ("particle_mass", 1.0)):  # a phantom would push hard
            a = getattr(m, name).numpy()
            a[n:] = value
            getattr(m, name).assign(a)
        fp = st.cluster_fp.numpy()
        fp[c:] = np.nan
        st.cluster_fp.assign(fp)
        return sim.model.particle_capacity > n and sim.model.cluster_capacity > c

    assert poison(dirty)
    for k in range(30):
        fa, fb = clean.step().fractures, dirty.step().fractures
        assert len(fa) == len(fb)
        if k % 10 == 9 and dirty.model.particle_capacity > dirty.particle_count:
            poison(dirty)  # again, over the rows a fracture may have freed or added
    np.testing.assert_array_equal(clean.positions(), dirty.positions())
    assert np.isfinite(dirty.positions()).all()


def test_strain_limit_passes_return_at_once_after_an_iteration_that_moved_nothing():
    """On CUDA the launches of strain limiting are unconditional and read the binding counts
    themselves: an iteration after one with ``binding[it - 1] == 0`` writes and counts nothing,
    the finishing pass with ``binding[0] == 0`` leaves the positions alone, and after an
    iteration that found nothing it moves the last result into place (checked by launching the
    kernels directly)."""
    import warp as wp

    from factories import box_scene, step_row_for

    from csm_ros.solver import Simulation, scene_params
    from csm_ros.solver.kernels.profile import PROFILE_CODES
    from csm_ros.solver.kernels.reductions import launch_per_cluster
    from csm_ros.solver.kernels.strain_limit import strain_limit_finish, strain_limit_iteration

    CSM = PROFILE_CODES["csm"]
    scene = box_scene(size=(0.6, 0.2, 0.2), spacing=0.05, n_clusters=4, seed=1)
    over = {"solver.device": "cpu", "solver.gravity": (0.0, 0.0, 0.0), "material.max_stretch": 0.1}
    sim = Simulation(scene, scene_params(scene, overrides=over))
    sim.step()
    m, st, sv = sim.state.topology, sim.state, sim.solver
    x = st.particle_q.numpy()
    x[: m.particle_count] *= np.array([1.6, 1.0, 1.0], np.float32)  # stretched beyond the limit
    st.particle_q.assign(x)
    cluster_model = [m.cluster_offsets, m.member_particle, m.member_mass, m.member_rest_offset, m.cluster_mass,
                     m.cluster_mass64, m.cluster_mq, m.cluster_aqq_inv]

    still = wp.zeros_like(st.particle_q)  # velocities and corrections: the start positions are x
    corrections = sv._limit_corrections  # the member corrections of buffers SL_A, SL_B
    start = [sv._limit_start_offset, sv._limit_spin_map, sv._limit_start_lever, sv._limit_start_ready]
    row = step_row_for(sim, 1.0 / 60.0)  # (h, relaxation 1)

    def cluster_pass(binding, it):  # the cluster part alone: in place, from SL_A into SL_A
        iteration_pass(binding, it, st.particle_q, still, into=0)

    def iteration_pass(binding, it, x_b, xc_b, into=1):
        launch_per_cluster(strain_limit_iteration, sim.model.cluster_capacity, device="cpu",
                           inputs=[m.active] + cluster_model + [m.particle_offsets, m.particle_members, m.member_share,
                                                                m.cluster_width, still, row, st.cluster_fp, 0,
                                                                st.particle_flags, m.cluster_body, sv.device_params.materials,
                                                                it, int(it == 0), CSM, 0, 0, binding, sv._limit_hint,
                                                                sv._limit_modes, sv._limit_moved, sv._limit_bound,
                                                                sv._limit_touched,
                                                                corrections[0],
                                                                st.particle_q, still],
                           outputs=[x_b, xc_b, corrections[into]] + start + [binding])

    def finish(binding, iterations, x_b, xc_b):
        wp.launch(strain_limit_finish, dim=sim.model.particle_capacity, device="cpu",
                  inputs=[m.active, m.particle_offsets, m.particle_members, corrections[(iterations - 1) % 2], binding,
                          iterations, st.particle_flags, row, CSM]
                  + ([st.particle_q, still] if (iterations - 1) % 2 == 0 else [x_b, xc_b]) + [x_b, xc_b],
                  outputs=[st.particle_q, wp.zeros_like(st.particle_q)])

    live = x[: m.particle_count]
    binding = wp.zeros(4, dtype=int, device="cpu")
    cluster_pass(binding, 1)  # binding[0] == 0: iteration 1 has nothing to do
    assert binding.numpy().tolist() == [0, 0, 0, 0]
    before = st.particle_q.numpy().copy()
    x_b, xc_b = wp.zeros_like(st.particle_q), wp.zeros_like(st.particle_q)
    iteration_pass(binding, 1, x_b, xc_b)  # binding[0] == 0: returns at once
    assert binding.numpy().tolist() == [0, 0, 0, 0] and not x_b.numpy().any()
    finish(binding, 2, x_b, xc_b)  # nothing bound: nothing written
    assert np.array_equal(st.particle_q.numpy(), before)
    cluster_pass(binding, 0)
    assert binding.numpy()[0] > 0
    iteration_pass(binding, 1, x_b, xc_b)  # the particle part of iteration 0, the cluster part of 1
    moved = x_b.numpy()[: m.particle_count]
    assert np.abs(moved - live).max() > 1e-3  # the limit binds: particles move
    assert binding.numpy()[1] > 0
    binding.assign(np.array([binding.numpy()[0], 0, 0, 0], np.int32))  # iteration 1 moved nothing
    finish(binding, 2, x_b, xc_b)  # the result of iteration 0 (buffer SL_B) moves into place
    assert np.array_equal(st.particle_q.numpy()[: m.particle_count], moved)


@pytest.mark.parametrize("device", DEVICES)
def test_eager_steps_take_the_graphs_branches(device):
    """Steps that are not replayed from the graph (the first two, and two after each parameter
    change) take the branches the graph takes (`conditional.run_if`: on CUDA the eager path is
    `wp.capture_if`, which reads the condition; on the CPU the host reads it in both): with
    fracture on but nothing breaking, a run whose parameter changes keep it eager a third of
    the time follows the run replayed from its graph to round-off, and neither rewrites the rest
    data (the topology rebuild, which re-derives every cluster's rest offsets at round-off, runs
    only when the topology changed: here never)."""
    def build():
        return pulled_bar(device, 1.0e6, speed=0.3)  # (stretches, never breaks)

    replayed, changed = build(), build()
    topo = replayed.state.topology
    rest = topo.member_rest_offset.numpy().copy()
    mq, aqq = topo.cluster_mq.numpy().copy(), topo.cluster_aqq_inv.numpy().copy()
    counts = (replayed.particle_count, replayed.cluster_count)
    launches = {"replayed": [], "changed": []}
    for k in range(90):
        launches["replayed"].append(replayed.step().launch)
        if k % 5 == 0:  # (a structural change that leaves the physics alone; it forces eager steps)
            changed.update_params(**{"solver.seed": 1 + (k // 5) % 2})
        launches["changed"].append(changed.step().launch)
    assert launches["replayed"].count("graph") >= 85
    assert launches["changed"].count("eager") >= 30
    for sim in (replayed, changed):
        assert sim.solver.fracture is not None and sim.solver.pipeline.fracture  # (the stage ran)
        assert (sim.particle_count, sim.cluster_count) == counts
        t = sim.state.topology
        assert np.array_equal(t.member_rest_offset.numpy(), rest)
        assert np.array_equal(t.cluster_mq.numpy(), mq) and np.array_equal(t.cluster_aqq_inv.numpy(), aqq)
    xa, xb = replayed.positions(), changed.positions()
    extent = float(np.ptp(xa, axis=0).max())
    assert np.abs(xa - xb).max() <= 100 * np.finfo(np.float32).eps * extent
    assert np.abs(xa - build().positions()).max() > 0.01  # (the bar did move: the runs are not trivially equal)
