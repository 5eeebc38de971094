"""Strain limiting's sparse iterations (issue 21): after an iteration where the limit bound in
some clusters and not in others, the per-iteration form computes again only the clusters that
bound where they were last computed or have a member that moved, and its particle part sums
the corrections only of the members of clusters that bind (`kernels/strain_limit.py`,
`limit_mode`). A cluster it skips would compute exactly what it computed before (all
zero corrections), so the result is the dense one bit for bit: the tests compare the two forms
on one machine (the same code on the same inputs, not a chaotic run's outcome) and check that
the skipping happens.
"""

import numpy as np
import pytest
import warp as wp

from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.kernels.active import ACTIVE_SLOTS, CLUSTERS
from csm_ros.solver.kernels.profile import PROFILE_CODES
from csm_ros.solver.kernels.strain_limit import limit_mode
from csm_ros.solver.step.substep import StrainLimit
from factories import box_scene, step_row_for
from test_strain_limit_kernels import H, Limit, _devices


def _bar(device, profile, precision="float32", iterations=8):
    """A bar of small clusters, stretched at one end and spinning: the limit binds in the
    stretched clusters first, in the others later or never."""
    scene = box_scene(size=(1.0, 0.2, 0.2), spacing=0.05, n_clusters=10, seed=3, radius=0.15)
    over = {"solver.device": device, "solver.precision": precision, "solver.gravity": (0.0, 0.0, 0.0),
            "material.max_stretch": 0.02, "solver.profile": profile, "solver.constraint_iterations": iterations}
    sim = Simulation(scene, scene_params(scene, overrides=over))
    x = sim.positions().astype(np.float64)
    right = x[:, 0] > 0.3
    x[right, 0] += 0.2 * (x[right, 0] - 0.3)
    v = np.cross([0.0, 0.0, 1.5], x)
    full = np.zeros((sim.state.particle_q.shape[0], 3))
    real = sim.model.precision.np_real
    full[: len(x)] = x
    sim.state.particle_q.assign(full.astype(real))
    full[: len(x)] = v
    sim.state.particle_qd.assign(full.astype(real))
    return sim


def _stage(lim, sparse):
    """One strain-limiting stage of the per-iteration form on `lim`'s state (a `Limit`):
    (positions, corrections of the substep, counts, modes of its iterations)."""
    from csm_ros.solver.kernels import strain_limit as sl
    from csm_ros.solver.step import substep as sub

    sim = lim.sim
    sol, st, t = sim.solver, sim.state, sim.state.topology
    cluster_model = [t.cluster_offsets, t.member_particle, t.member_mass, t.member_rest_offset, t.cluster_mass,
                     t.cluster_mass64, t.cluster_mq, t.cluster_aqq_inv]
    s = sub.Substep(sol, st, 0, 1, lim.profile, lim.profile == PROFILE_CODES["reference_2016"], 0,
                    cluster_model=cluster_model, particle_model=[], goal_model=[])
    wp.copy(sol.device_params.step, step_row_for(sim, H))
    sol._strain_binding.zero_()
    stage = StrainLimit()
    stage.fused, stage.sparse = False, sparse
    stage.run(s)
    n = int(sim.params.solver_constraint_iterations)
    modes = sol._limit_modes.numpy()[: n * sl.MODES].reshape(n, sl.MODES)
    return sim.positions(), sol._x_corr.numpy()[: sim.particle_count], sol._strain_binding.numpy()[:n], modes


@pytest.mark.parametrize("device", _devices())
@pytest.mark.parametrize("profile", ["csm", "reference_2016"])
@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("seed", [5, 8])
def test_a_sparse_stage_ends_where_a_dense_one_does_bit_for_bit(device, profile, precision, seed):
    """A bar stretched at one end, where clusters start to bind in later iterations (pulled by
    their neighbours' corrections): the per-iteration form with sparse iterations that skip
    clusters ends with the positions and corrections of the all-dense one, bit for bit, and
    clears every member mark."""
    from csm_ros.solver.kernels import strain_limit as sl

    got = {}
    for sparse in (True, False):
        lim = Limit(device, precision, profile, seed=seed, one_end=True)
        got[sparse] = _stage(lim, sparse)
        if sparse:
            assert not lim.sim.solver._limit_touched.numpy().any()
    x, corr, binding, modes = got[True]
    ran = np.concatenate([[True], binding[:-1] > 0])
    assert binding[0] > 0 and modes[ran][:, sl.MODE_SELECT].any(), "some iteration must skip clusters"
    assert (np.diff(got[False][2][binding > 0]) > 0).any(), "a cluster must start to bind in a later iteration"
    np.testing.assert_array_equal(binding, got[False][2])
    np.testing.assert_array_equal(x, got[False][0])
    np.testing.assert_array_equal(corr, got[False][1])


@pytest.mark.parametrize("device", _devices())
def test_steps_with_sparse_iterations_end_where_dense_ones_do(device, monkeypatch):
    """Whole steps (matching, goals, strain limiting; captured once the step settles), sparse
    against every iteration dense: the same positions and velocities bit for bit, each
    iteration that ran either dense or sparse, no member mark left after a step."""
    from csm_ros.solver.kernels import strain_limit as sl

    monkeypatch.setattr(StrainLimit, "fused", False)
    sims = {}
    selected = bound = 0
    for sparse in (True, False):
        monkeypatch.setattr(StrainLimit, "sparse", sparse)
        sim = sims[sparse] = _bar(device, "csm")
        for _ in range(6):
            sim.step()
            if sparse:
                binding = sim.solver._strain_binding.numpy()[:8]
                ran = np.concatenate([[True], binding[:-1] > 0])  # (the last substep's iterations)
                modes = sim.solver._limit_modes.numpy()[: 8 * sl.MODES].reshape(8, sl.MODES)[ran]
                selected += int(modes[:, sl.MODE_SELECT].sum())
                bound += int(binding.sum())
                assert (modes[:, sl.MODE_DENSE] + modes[:, sl.MODE_SPARSE] == 1).all()
                assert not sim.solver._limit_touched.numpy().any()
    assert bound > 0, "the limit must bind"
    assert selected > 0, "some iteration must have skipped the clusters that cannot bind"
    np.testing.assert_array_equal(sims[True].positions(), sims[False].positions())
    np.testing.assert_array_equal(sims[True].velocities(), sims[False].velocities())


@pytest.mark.parametrize("device", _devices())
def test_a_sparse_iteration_computes_only_the_clusters_that_can_bind(device):
    """The cluster part of a sparse iteration that skips (select) leaves the member
    corrections of a cluster alone unless it bound where last computed (``bound``) or one of
    its members moved (``moved``); the clusters it computes count where they bind and record
    it in ``bound``."""
    lim = Limit(device, "float32", seed=3, one_end=True)
    sv, topo = lim.sim.solver, lim.topo
    C = topo.cluster_count
    member_cluster = topo.member_cluster
    from csm_ros.solver.kernels import strain_limit as sl

    # iteration 1 after a sparse iteration 0 where some clusters bound: it skips
    counts = wp.array([1, 0], dtype=int, device=device)
    recorded = np.zeros(2 * sl.MODES, np.int32)
    recorded[sl.MODE_SPARSE] = 1
    modes = wp.array(recorded, dtype=int, device=device)
    poison = np.full((sv._limit_corrections[0].shape[0], 3), 7.0, np.float32)

    def run(moved_particles, bound_clusters):
        moved = np.zeros(sv._limit_moved.shape[0], np.int32)
        moved[list(moved_particles)] = 1
        sv._limit_moved.assign(moved)
        bound = np.zeros(sv._limit_bound.shape[0], np.int32)
        bound[list(bound_clusters)] = 1
        sv._limit_bound.assign(bound)
        sv._limit_corrections[0].assign(poison)
        got, count = lim.cluster_part(0, sparse=1, nth=1, counts=counts, modes=modes)
        assert modes.numpy()[sl.MODES + sl.MODE_SELECT] == 1  # (recorded by the first cluster)
        computed = {c for c in range(C) if not (got[member_cluster == c] == 7.0).all()}
        return computed, count, sv._limit_bound.numpy()[:C].copy()

    _, count = lim.cluster_part(1)  # (the substep's first iteration: every cluster, start offsets)
    assert 0 < count < C, "the limit must bind in some clusters only"
    computed, count, _ = run((), ())
    assert computed == set() and count == 0  # nothing moved, nothing bound: every cluster skipped
    p = int(topo.member_particle[np.flatnonzero(member_cluster == 0)[0]])
    of_p = set(member_cluster[topo.member_particle == p].tolist())
    other = next(c for c in range(C) if c not in of_p)
    computed, count, bound = run({p}, {other})
    assert computed == of_p | {other}
    assert count == int(bound[sorted(computed)].sum())  # the computed ones record whether they bound


@wp.kernel
def _modes_of(counts: wp.array(dtype=int), active: wp.array(dtype=int), hint: wp.array(dtype=int),
              modes: wp.array(dtype=int), out: wp.array(dtype=int)):
    k = wp.tid()
    sparse, select = limit_mode(k, counts, active, hint, modes)
    out[2 * k] = sparse
    out[2 * k + 1] = select


def test_modes_pick_sparse_only_after_an_iteration_that_left_clusters_unbound():
    """`limit_mode`: iteration 0 follows the hint; a later one is sparse after a count above 0
    that leaves more than an eighth of the live clusters unbound, and skips clusters (select)
    only where the iteration before was sparse too (as recorded in ``modes``)."""
    from csm_ros.solver.kernels import strain_limit as sl

    active = np.zeros(ACTIVE_SLOTS, np.int32)
    active[CLUSTERS] = 5
    active = wp.array(active, dtype=int, device="cpu")
    counts = wp.array([5, 3, 2, 0, 0], dtype=int, device="cpu")
    recorded = np.zeros(5 * sl.MODES, np.int32)
    recorded[sl.MODES * np.arange(5) + sl.MODE_SPARSE] = [1, 0, 1, 1, 0]  # (what the iterations recorded)
    out = wp.zeros(10, dtype=int, device="cpu")
    for hint in (1, 0):
        wp.launch(_modes_of, dim=5, device="cpu", inputs=[counts, active, wp.array([hint], dtype=int, device="cpu"),
                                                           wp.array(recorded, dtype=int, device="cpu")], outputs=[out])
        got = out.numpy().reshape(5, 2)
        assert got[:, 0].tolist() == [hint, 0, 1, 1, 0]
        assert got[:, 1].tolist() == [0, 0, 0, 1, 0]
    active8 = np.zeros(ACTIVE_SLOTS, np.int32)
    active8[CLUSTERS] = 8
    counts = wp.array([7, 6, 0], dtype=int, device="cpu")  # 7 of 8 bound: dense; 6 of 8: sparse
    wp.launch(_modes_of, dim=3, device="cpu", inputs=[counts, wp.array(active8, dtype=int, device="cpu"),
                                                       wp.zeros(1, dtype=int, device="cpu"),
                                                       wp.array(recorded, dtype=int, device="cpu")], outputs=[out])
    assert out.numpy().reshape(5, 2)[1:3, 0].tolist() == [0, 1]
