"""Strain limiting's kernels against the NumPy oracle, membership by membership (issue 21).

The cluster part stores each membership's share-weighted correction (`member_correction`),
from start offsets and inverse inertias it computes where a cluster first binds in a substep
and reuses in the substep's later iterations. These tests launch the kernels directly (the
CPU's per-iteration form) and compare every membership's correction with the oracle's
(`oracles.step.member_limit_corrections`), in the first iteration and in a later one that
reuses the start offsets after the positions moved, and check that the corrections of every
cluster carry no linear and no angular impulse about its start centre.
"""

import numpy as np
import pytest
import warp as wp

from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.kernels.profile import PROFILE_CODES
from csm_ros.solver.kernels.reductions import launch_per_cluster
from csm_ros.solver.oracles.step import member_limit_corrections
from factories import box_scene, step_row_for

H = 1.0 / 60.0


def _devices():
    wp.init()
    return ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


class Limit:
    """A stretched, moving box whose limit binds; `cluster_part` / `particle_part` launch the
    kernels of one iteration on its state (x, v, x_correction)."""

    def __init__(self, device, precision, profile="csm", seed=3, one_end=False):
        if one_end:  # a bar of small clusters stretched at one end only (the others bind later)
            scene = box_scene(size=(1.0, 0.2, 0.2), spacing=0.05, n_clusters=10, seed=seed, radius=0.15)
        else:
            scene = box_scene(size=(0.6, 0.25, 0.25), spacing=0.05, n_clusters=5, seed=seed)
        over = {"solver.device": device, "solver.precision": precision, "solver.gravity": (0.0, 0.0, 0.0),
                "material.max_stretch": 0.02, "solver.profile": profile}
        self.sim = sim = Simulation(scene, scene_params(scene, overrides=over))
        self.profile = PROFILE_CODES[profile]
        self.real = sim.model.precision.np_real
        st = sim.state
        rng = np.random.default_rng(seed)
        x0 = sim.positions().astype(np.float64)
        if one_end:
            self.x = x0.copy()
            right = x0[:, 0] > 0.3
            self.x[right, 0] += 0.2 * (x0[right, 0] - 0.3)
        else:
            self.x = x0 @ (np.eye(3) + 0.2 * rng.standard_normal((3, 3))).T + 0.01 * rng.standard_normal(x0.shape)
        self.v = np.cross([0.3, -1.0, 2.0], self.x) + rng.standard_normal(3)  # spinning, drifting
        self.x_start = self.x - H * self.v  # (x_correction 0: the start positions of the substep)
        self._put(st.particle_q, self.x)
        self._put(st.particle_qd, self.v)
        self._put(sim.solver._x_corr, np.zeros_like(self.x))
        self.topo = st.topology.host()

    def _put(self, array, rows):
        full = np.zeros((array.shape[0], 3))
        full[: len(rows)] = rows
        array.assign(full.astype(self.real))

    def cluster_part(self, first, sparse=0, nth=0, counts=None, modes=None):
        """(member corrections, count); ``sparse`` 1: the substep's iteration `nth` of the
        per-iteration form, its mode from `counts` and `modes` (`strain_limit.limit_mode`)."""
        sim, t, st, sv = self.sim, self.sim.state.topology, self.sim.state, self.sim.solver
        sv._strain_binding.zero_()
        counts = sv._strain_binding if counts is None else counts
        modes = sv._limit_modes if modes is None else modes
        xs = [st.particle_q, sv._x_corr]
        launch_per_cluster(
            sim.model.precision.kernels("strain_limit").strain_limit_iteration, sim.model.cluster_capacity,
            device=sim.model.device,
            inputs=[t.active, t.cluster_offsets, t.member_particle, t.member_mass, t.member_rest_offset,
                    t.cluster_mass, t.cluster_mass64, t.cluster_mq, t.cluster_aqq_inv, t.particle_offsets,
                    t.particle_members, t.member_share, t.cluster_width, st.particle_qd, step_row_for(sim, H),
                    st.cluster_fp, 0, st.particle_flags, t.cluster_body, sv.device_params.materials, 0, int(first),
                    self.profile, sparse, nth, counts, sv._limit_hint, modes, sv._limit_moved, sv._limit_bound,
                    sv._limit_touched,
                    sv._limit_corrections[0]] + xs,
            outputs=xs + [sv._limit_corrections[0], sv._limit_start_offset, sv._limit_spin_map,
                          sv._limit_start_lever, sv._limit_start_ready, sv._strain_binding])
        K = len(self.topo.member_particle)
        return sv._limit_corrections[0].numpy()[:K].astype(np.float64), int(sv._strain_binding.numpy()[0])

    def particle_part(self):
        sim, t, st, sv = self.sim, self.sim.state.topology, self.sim.state, self.sim.solver
        xs = [st.particle_q, sv._x_corr]
        wp.launch(sim.model.precision.kernels("strain_limit").strain_limit_finish, dim=sim.model.particle_capacity,
                  device=sim.model.device,
                  inputs=[t.active, t.particle_offsets, t.particle_members, sv._limit_corrections[0],
                          sv._strain_binding, 1, st.particle_flags, step_row_for(sim, H), self.profile] + xs
                  + [sv._sl_x, sv._sl_x_corr],
                  outputs=xs)
        return sim.positions().astype(np.float64)

    def expected(self, x):
        params = self.sim.params
        dz = member_limit_corrections(self.topo, x, np.tile(np.eye(3), (self.topo.cluster_count, 1, 1)), params,
                                      False, x_start=self.x_start)
        return self.topo.member_share[:, None] * dz


TOL = {"float32": 2e-4, "float64": 1e-9}


@pytest.mark.parametrize("device", _devices())
@pytest.mark.parametrize("precision", list(TOL))
@pytest.mark.parametrize("profile", ["csm", "reference_2016"])
def test_member_corrections_match_the_oracle_in_the_first_and_a_later_iteration(device, precision, profile):
    """The second iteration reuses the start offsets of the first (csm): its corrections match
    the oracle's about the same start positions, though x and x_correction have moved."""
    lim = Limit(device, precision, profile)
    x = lim.x
    for first in (1, 0):
        got, binding = lim.cluster_part(first)
        want = lim.expected(x)
        scale = np.abs(want).max()
        assert binding > 0 and scale > 1e-4, "the limit must bind"
        assert np.abs(got - want).max() <= TOL[precision] * scale, f"iteration {1 - first}"
        x_next = lim.particle_part()
        assert np.abs(x_next - x).max() > 0.1 * scale  # (the particles moved between the two)
        x = x_next


@pytest.mark.parametrize("device", _devices())
@pytest.mark.parametrize("precision", list(TOL))
def test_each_clusters_corrections_carry_no_impulse(device, precision):
    """Sum over a cluster's members of mu / share * correction (the particle's mass times its
    move from this cluster) and of its moment about the start centre are zero to round-off of
    the corrections' size, in both iterations (the second reuses the start offsets)."""
    lim = Limit(device, precision, seed=5)
    topo = lim.topo
    c = topo.member_cluster
    mass = topo.member_mass / topo.member_share  # the particle's mass
    C = topo.cluster_count
    mu = topo.member_mass
    start = lim.x_start[topo.member_particle]
    centre = np.stack([np.bincount(c, weights=mu * start[:, k], minlength=C) for k in range(3)], 1)
    centre /= np.bincount(c, weights=mu, minlength=C)[:, None]
    eps = 4e-6 if precision == "float32" else 1e-12
    for first in (1, 0):
        got, _ = lim.cluster_part(first)
        impulse = mass[:, None] * got
        lever = start - centre[c]
        linear = np.stack([np.bincount(c, weights=impulse[:, k], minlength=C) for k in range(3)], 1)
        moment = np.cross(lever, impulse)
        angular = np.stack([np.bincount(c, weights=moment[:, k], minlength=C) for k in range(3)], 1)
        size = np.bincount(c, weights=np.linalg.norm(impulse, axis=1), minlength=C)
        arm = np.bincount(c, weights=np.linalg.norm(moment, axis=1), minlength=C)
        assert (size > 0).all()
        assert (np.linalg.norm(linear, axis=1) <= eps * size).all(), np.linalg.norm(linear, axis=1) / size
        assert (np.linalg.norm(angular, axis=1) <= eps * arm).all(), np.linalg.norm(angular, axis=1) / arm
        lim.particle_part()


@pytest.mark.parametrize("device", _devices())
@pytest.mark.parametrize("precision", list(TOL))
def test_a_cluster_that_binds_later_takes_the_substeps_start_offsets(device, precision):
    """A cluster that first binds in a later iteration computes its start offsets then, from
    x - x_correction - h v (the substep's start positions, though x and x_correction moved):
    its corrections match the oracle's about the same start positions."""
    lim = Limit(device, precision, seed=3, one_end=True)
    x, counts = lim.x, []
    for first in (1, 0, 0, 0):
        got, binding = lim.cluster_part(first)
        want = lim.expected(x)
        counts.append(binding)
        assert np.abs(got - want).max() <= TOL[precision] * np.abs(want).max(), f"iteration {len(counts) - 1}"
        x = lim.particle_part()
    assert 0 < counts[0] < lim.topo.cluster_count
    assert max(counts[1:]) > counts[0], counts  # (some cluster first bound after the first iteration)
