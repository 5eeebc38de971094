"""The reference_2016 profile's self-collision stage: scratch buffers and launches of
`kernels/reference_collision.py` (cluster proxies, ALGORITHM.md 10.8)."""

from __future__ import annotations

import numpy as np
import warp as wp

from csm_ros.solver.kernels.reductions import launch_per_cluster
from csm_ros.solver.kernels.scan import Scanner
from csm_ros.solver.step import host_threads


class ReferenceCollisionStage:
    """Per step: every cluster's centres and A = A_pq A_qq^-1 (and inverse), the clusters that
    hold particles of one lineage, each cluster's proxy partners, then the particles' proxy
    corrections (positions only)."""

    def __init__(self, model):
        self.model = model
        self._capacity = None
        self.fit_capacity()

    def fit_capacity(self) -> None:
        m = self.model
        if self._capacity == (m.particle_capacity, m.cluster_capacity):
            return
        N, C, d = m.particle_capacity, m.cluster_capacity, m.device
        self._capacity = (N, C)
        self.com = wp.zeros(C, dtype=wp.vec3d, device=d)
        self.rest_com = wp.zeros(C, dtype=wp.vec3d, device=d)
        self.transform = wp.zeros(C, dtype=m.precision.mat33, device=d)
        self.transform_inv = wp.zeros(C, dtype=m.precision.mat33, device=d)
        self.neighbours = wp.zeros(C * C, dtype=int, device=d)
        self.partners = wp.zeros(C * C, dtype=int, device=d)
        self.partner_count = wp.zeros(C, dtype=int, device=d)
        # particles grouped by lineage (a lineage id is below the particle capacity)
        self.lineage_counts = wp.zeros(N, dtype=int, device=d)
        self.lineage_starts = wp.zeros(N, dtype=int, device=d)
        self.lineage_cursor = wp.zeros(N, dtype=int, device=d)
        self.lineage_order = wp.zeros(N, dtype=int, device=d)
        self.scan_total = wp.zeros(1, dtype=int, device=d)
        self.scanner = Scanner(N, d)
        radius = np.asarray(m.body_cluster_radius, m.precision.np_real).reshape(-1)
        self.body_radius = wp.array(radius if len(radius) else np.zeros(1, m.precision.np_real),
                                    dtype=m.precision.real, device=d)

    def run(self, state) -> None:
        m, t, x = self.model, state.topology, state.particle_q
        N, C, dev = m.particle_capacity, m.cluster_capacity, m.device
        self.fit_capacity()
        k = m.precision.kernels("reference_collision")
        launch_per_cluster(k.reference_cluster_transforms, C, device=dev,
                           inputs=[t.active, t.cluster_offsets, t.member_particle, t.member_mass, t.cluster_mass64,
                                   t.cluster_aqq_inv, t.rest_positions, x],
                           outputs=[self.com, self.rest_com, self.transform, self.transform_inv])
        lineage = state.particle_lineage
        self.lineage_counts.zero_()
        self.lineage_cursor.zero_()
        self.neighbours.zero_()
        host_threads.launch(k.lineage_count, dim=N, device=dev, inputs=[t.active, lineage, self.lineage_counts])
        self.scanner.exclusive_scan(self.lineage_counts, self.lineage_starts, self.scan_total, 0)
        host_threads.launch(k.lineage_fill, dim=N, device=dev,
                            inputs=[t.active, lineage, self.lineage_starts, self.lineage_cursor, self.lineage_order])
        host_threads.launch(k.lineage_neighbours, dim=N, device=dev,
                            inputs=[t.active, lineage, self.lineage_starts, self.lineage_counts, self.lineage_order,
                                    t.particle_offsets, t.particle_members, t.member_cluster, C],
                            outputs=[self.neighbours])
        host_threads.launch(k.proxy_partners, dim=C, device=dev,
                            inputs=[t.active, t.cluster_offsets, t.cluster_width, state.cluster_sibling, self.com,
                                    self.neighbours, C],
                            outputs=[self.partners, self.partner_count])
        host_threads.launch(k.reference_self_collide, dim=N, device=dev,
                            inputs=[t.active, t.particle_offsets, t.particle_members, t.member_cluster,
                                    t.cluster_width, t.cluster_body, state.cluster_proxy_centre,
                                    state.cluster_proxy_planes, state.cluster_proxy_plane_count, self.com, self.rest_com, self.transform,
                                    self.transform_inv, self.partners, self.partner_count, C, self.body_radius,
                                    m.cluster_collision_blend],
                            outputs=[x])
