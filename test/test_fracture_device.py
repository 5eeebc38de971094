"""The device topology change (`kernels/topology_change.py`, `kernels/pieces.py`) against its
NumPy oracle (`splitting.apply_fracture`, `fragments.carry_piece_ids`), step by step.

Each check takes a running simulation, snapshots its host topology, positions and detection
outputs, runs the fracture stage once on the device (outside the step, eagerly) and compares
the result with the oracle applied to the same inputs: the same particles, clusters,
memberships, events and fragment ids, masses to float32 rounding, mass conserved.
"""

import warnings

import numpy as np
import pytest
import warp as wp

from csm_ros.scenes import load_scene
from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.topology.fragments import carry_piece_ids
from csm_ros.solver.topology.splitting import Candidate, apply_fracture, check_topology
from factories import box_scene

wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


def pulled_box(device, seed, toughness=0.08, plastic=False, precision="float32"):
    scene = box_scene(size=(1.0, 0.25, 0.2), spacing=0.05, n_clusters=14, seed=seed)
    over = {"solver.device": device, "solver.precision": precision, "solver.gravity": (0, 0, 0), "fracture.enabled": True,
            "fracture.toughness": toughness, "material.stiffness": 0.5, "material.damping": 0.1}
    if plastic:
        over.update({"material.yield": 0.05, "material.flow_rate": 0.5})
    sim = Simulation(scene, scene_params(scene, overrides=over))
    x = sim.positions()
    rng = np.random.default_rng(seed)
    v = np.zeros((sim.model.particle_capacity, 3), np.float32)
    v[: len(x)] = np.sign(x[:, :1]) * np.array([1.5, 0.0, 0.0]) + 0.3 * rng.normal(size=(len(x), 3))
    sim.state.particle_qd.assign(v)
    return roomy(sim)


def roomy(sim, factor=8):
    """Reallocate with `factor` times the capacities, so no compared change is deferred for
    growth (a change that does not fit is deferred by design: `test_growth_defers_then_splits`)."""
    m, state = sim.model, sim.state
    m.capacity_cap = max(m.capacity_cap, 2.0 * factor)
    state.reallocate(m, tuple(factor * c for c in m.capacities))
    sim.solver.notify_model_changed()
    return sim


def change_once(sim):
    """Run the fracture stage once and compare it with the oracle. Returns the event count."""
    solver, state, model, params = sim.solver, sim.state, sim.model, sim.params
    stage = solver.fracture
    topo = state.topology.host()
    x = sim.positions().astype(np.float64)
    rows = state.to_host()
    stretch = solver.cluster_stretch.numpy()[: topo.cluster_count].copy()
    normal = solver.cluster_stretch_dir.numpy()[: topo.cluster_count].astype(np.float64)
    solver.mirror.before_launch(state.step)
    stage.record(solver, state, params)
    solver.mirror.record(solver._nonfinite, stage.counters)  # (the end of a step: its mirror row)
    solver.mirror.submitted(stage.host_events)
    state.step += 1
    stage.step_submitted(state)
    stage.resolve()
    assert stage.needs is None, f"the change was deferred for growth ({stage.needs}): give the test more room"
    excess = stage.cluster_excess.numpy()[: topo.cluster_count]
    cands = [Candidate(int(c), normal[c], float(stretch[c]), float(excess[c])) for c in np.flatnonzero(excess > 0)]
    gamma = np.array([float(params.material_max_stretch)] * (int(topo.particle_body.max()) + 1))
    theta = float(params.fracture_outlier_threshold)
    ch = apply_fracture(topo, x, cands, outlier_threshold=theta, max_stretch=gamma,
                        min_cluster_size=int(params.fracture_min_cluster_size), reference_mass=model.total_mass)
    got = state.topology.host()
    want = ch.topology
    assert check_topology(got) == []
    assert (got.particle_count, got.cluster_count, got.membership_count) == \
           (want.particle_count, want.cluster_count, want.membership_count)
    np.testing.assert_array_equal(got.cluster_offsets, want.cluster_offsets)
    np.testing.assert_array_equal(got.member_particle, want.member_particle)
    np.testing.assert_array_equal(got.particle_members, want.particle_members)
    np.testing.assert_allclose(got.masses, want.masses, rtol=2e-5)
    np.testing.assert_allclose(got.member_share, want.member_share, rtol=2e-5, atol=1e-6)
    np.testing.assert_allclose(got.rest_positions, want.rest_positions, atol=1e-6)
    np.testing.assert_allclose(got.member_rest_offset, want.member_rest_offset, atol=2e-6)
    np.testing.assert_array_equal(got.cluster_rank, want.cluster_rank)
    # mass: conserved up to the removed particles, to float32 rounding
    assert abs(got.masses.sum() + ch.removed_mass - topo.masses.sum()) <= 1e-6 * topo.masses.sum()
    # state rows follow their sources
    after = state.to_host()
    np.testing.assert_array_equal(after["particle_q"], rows["particle_q"][ch.particle_source])
    np.testing.assert_array_equal(after["particle_qd"], rows["particle_qd"][ch.particle_source])
    np.testing.assert_array_equal(after["cluster_fp"], rows["cluster_fp"][ch.cluster_source])
    # events
    events = stage.result(state.step)["events"]
    assert [(e.cluster, e.new_cluster) for e in events] == [(e.cluster, e.new_cluster) for e in ch.events]
    for a, b in zip(events, ch.events):
        np.testing.assert_allclose(a.location, b.location, atol=1e-5)
        np.testing.assert_allclose(a.normal, b.normal, atol=1e-5)
        assert a.step == state.step
    # fragment ids: the oracle's policy on the carried piece roots
    ids, piece, table, _ = carry_piece_ids(want, rows["cluster_piece"][ch.cluster_source],
                                           rows["piece_fragment"], stage.pieces()[1] - 0)
    if len(events) or ch.outlier_clones or ch.culled_clusters or ch.removed_particles:
        frag = after["particle_fragment"]
        # one id per piece, pieces told apart the same way
        _, inv_got = np.unique(frag, return_inverse=True)
        _, inv_want = np.unique(ids, return_inverse=True)
        assert len(np.unique(inv_got)) == len(np.unique(inv_want))
        pairs = np.unique(np.stack([inv_got, inv_want], 1), axis=0)
        assert len(pairs) == len(np.unique(inv_got))
        assert stage.pieces()[0] == len(np.unique(frag))
    return len(events)


def step_and_compare(sim, steps):
    """`steps` steps, each followed by one oracle-checked change; returns the events made."""
    total = 0
    for _ in range(steps):
        sim.step()
        total += change_once(sim)
    return total


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_device_change_matches_oracle_on_random_pulled_boxes(device, seed):
    sim = pulled_box(device, seed, plastic=bool(seed % 2))
    events = step_and_compare(sim, 25)
    assert events >= 1  # the boxes are pulled apart hard enough to split


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", [0, 1])
def test_float64_change_matches_oracle(device, seed):
    """The same kernels built in float64 (`solver.precision`) make the same topology changes."""
    sim = pulled_box(device, seed, plastic=bool(seed % 2), precision="float64")
    assert sim.state.particle_q.dtype == wp.vec3d and sim.state.topology.member_mass.dtype == wp.float64
    assert step_and_compare(sim, 25) >= 1


@pytest.mark.parametrize("device", DEVICES)
def test_outliers_split_off_like_the_oracle(device):
    """Particles dragged far from their clusters are split off (one clone per outlying
    membership), in a step without candidates as in one with: the same as the oracle."""
    sim = pulled_box(device, 4, toughness=10.0)  # no candidates
    sim.step()
    x = sim.state.particle_q.numpy()
    x[[3, 40, 41, 200]] += np.array([0.0, 0.0, 0.6], np.float32)
    sim.state.particle_q.assign(x)
    n0 = sim.particle_count
    change_once(sim)
    assert sim.particle_count > n0  # clones were made
    assert check_topology(sim.state.topology.host()) == []


@pytest.mark.parametrize("name,steps", [("broken_heart", 85), ("twisting_bar_fracture", 450),
                                        ("fracturing_ball", 250)])
def test_device_change_matches_oracle_on_bundled_scene(name, steps):
    scene = load_scene(name)
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu"}))
    events = 0
    for _ in range(steps):
        r = sim.step()
        events += len(r.fractures)
        if events:
            break
    assert events >= 1, f"{name}: no fracture in {steps} steps"
    roomy(sim)
    # from the first fracture on, every change agrees with the oracle (change_once asserts it)
    step_and_compare(sim, 6)


@pytest.mark.parametrize("device", DEVICES)
def test_fracturing_step_replays_the_same_graph(device):
    sim = pulled_box(device, 5)
    launches, fractured = [], False
    for _ in range(40):
        r = sim.step()
        launches.append(r.launch)
        if r.fractures and r.launch == "graph":
            fractured = True
    assert fractured
    # captured once after the warm-up steps and never again: fractures replay the same graph
    assert launches.count("capture") == 1
    assert all(kind == "graph" for kind in launches[launches.index("capture") + 1:])


@pytest.mark.skipif(len(DEVICES) < 2, reason="needs a CUDA device")
def test_cpu_and_cuda_make_the_same_first_changes():
    """From the same start, the first steps that change the topology make the same events and
    counts on CPU and CUDA (only until chaos separates the float32 trajectories: 12 steps)."""
    runs = {}
    for device in DEVICES:
        sim = pulled_box(device, 11)
        log = []
        for _ in range(12):
            r = sim.step()
            log.append((r.particle_count, r.cluster_count, [(e.cluster, e.new_cluster) for e in r.fractures]))
        runs[device] = log
    first = [entry for entry in runs["cpu"] if entry[2]]
    assert first, "no fracture in 12 steps"
    k = runs["cpu"].index(first[0])
    assert runs["cuda:0"][:k + 1] == runs["cpu"][:k + 1]


def test_growth_defers_then_splits():
    """A change that does not fit the buffers changes nothing and says what it needs; the next
    step grows the buffers (outside the graph) and splits."""
    scene = box_scene(size=(1.0, 0.25, 0.2), spacing=0.05, n_clusters=14, seed=0)
    over = {"solver.device": "cpu", "solver.gravity": (0, 0, 0), "fracture.enabled": True,
            "fracture.toughness": 0.0, "fracture.toughness_boost": 0.0}
    sim = Simulation(scene, scene_params(scene, overrides=over))
    caps = sim.model.capacities
    v = np.zeros((caps[0], 3), np.float32)
    v[: sim.particle_count, 0] = np.sign(sim.positions()[:, 0]) * 2.0
    sim.state.particle_qd.assign(v)
    events = sum(len(sim.step().fractures) for _ in range(20))
    assert sim.model.capacities[0] > caps[0]
    assert events >= 3
    assert check_topology(sim.state.topology.host()) == []


def test_long_run_keeps_csr_consistent_and_mass_conserved():
    """120 steps of a box torn apart: after every step the CSRs are consistent and the mass is
    conserved to 1e-6 relative in every step that removed no particle (left in no cluster)."""
    from csm_ros.solver.kernels import topology_change as tk

    sim = pulled_box("cpu", 7)
    mass = sim.state.topology.host().masses.sum()
    conserved = 0
    for _ in range(120):
        report = sim.step()
        topo = sim.state.topology.host()
        assert check_topology(topo) == []
        assert np.isfinite(sim.positions()).all()
        removed = sim.solver.fracture.result(report.step)["counters"][tk.REMOVED]
        now = topo.masses.sum()
        if removed == 0:
            assert abs(now - mass) <= 1e-6 * mass
            conserved += 1
        else:
            assert now < mass
        mass = now
    assert conserved >= 60


def test_rest_data_kept_through_changes_equal_a_fresh_derivation():
    """A topology change derives the rest data again only for the split halves, the clusters
    whose effective masses changed and those not derived on the device yet
    (`TopologyArrays.cluster_derived`); every other cluster keeps the rest data it carried
    through the compaction, which must be exactly what deriving every cluster again gives."""
    from csm_ros.solver.kernels import topology_change as tk
    from csm_ros.solver.kernels.reductions import launch_per_cluster

    scene = load_scene("fracturing_ball")
    # (large halves culled: their particles' other memberships get new effective masses)
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu", "fracture.min_cluster_size": 40}))
    changes = 0
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)  # (a recovery from a non-finite state fails the test)
        for _ in range(160):
            sim.step()
            sim.solver.fracture.resolve()
            changes += int(sim.solver.fracture.last_counters[tk.CHANGED] > 0)
    assert changes >= 3
    stage, ta = sim.solver.fracture, sim.state.topology
    C, K = ta.cluster_count, ta.membership_count
    derived = ta.cluster_derived.numpy()[:C]
    assert derived.all()  # (every cluster derived at the first change, then carried or derived again)
    per_cluster = ("cluster_mass", "cluster_mass64", "cluster_mq", "cluster_aqq_inv", "cluster_width", "cluster_rank")
    per_member = ("member_share", "member_rest_offset", "member_particle", "member_mass")
    kept = {n: getattr(ta, n).numpy()[:C].copy() for n in per_cluster}
    kept |= {n: getattr(ta, n).numpy()[:K].copy() for n in per_member}
    stage.work.cluster_dirty.fill_(1)
    t = ta.struct()
    launch_per_cluster(stage.tk.rederive_clusters, C, device="cpu", inputs=[t, t, stage.work], outputs=[])
    for n in per_cluster:
        np.testing.assert_array_equal(getattr(ta, n).numpy()[:C], kept[n], err_msg=n)
    for n in per_member:
        np.testing.assert_array_equal(getattr(ta, n).numpy()[:K], kept[n], err_msg=n)
