"""The fracture stage: device detection, then (only in a step with candidates) the host-side
topology change of `splitting.apply_fracture`, re-upload, and fragment relabelling.

Several fractures in one step (decision 9): candidates are taken in decreasing excess
(ties by cluster id); a candidate sharing a particle with an already chosen one waits for
the next step; so CPU and CUDA make the same choices from the same state.
"""

from __future__ import annotations

import time
import warnings

import numpy as np
import warp as wp

from .fragments import label_fragments, stable_fragment_ids
from .kernels.fracture import detect_fracture
from .splitting import Candidate, apply_fracture
from .state import CLUSTER_FIELDS, PARTICLE_FIELDS


class FractureStage:
    """Owns the detection buffers; `run` returns the events of this step (possibly empty)."""

    def __init__(self, model):
        self.model = model
        self.exhausted = False
        self.host_ms = 0.0
        self._allocate()

    def _allocate(self) -> None:
        self.cluster_excess = wp.zeros(self.model.cluster_capacity, dtype=float, device=self.model.device)
        self.candidate_count = wp.zeros(1, dtype=int, device=self.model.device)

    def fit_capacity(self) -> None:
        """Reallocate for the model's current cluster capacity (outside the captured step)."""
        if self.cluster_excess.shape[0] != self.model.cluster_capacity:
            self._allocate()

    def detect(self, solver, state, params) -> None:
        """Launch detection (inside the captured step)."""
        m = self.model
        self.candidate_count.zero_()
        wp.launch(detect_fracture, dim=m.cluster_capacity, device=m.device,
                  inputs=[m.active, solver.cluster_stretch, state.cluster_toughness_scale, m.cluster_body,
                          solver.materials.rows,
                          float(params.fracture_toughness_boost), float(params.fracture_toughness_falloff),
                          float(params.solver_dt), int(bool(params.fracture_delay_repeated))],
                  outputs=[state.cluster_fracture_clock, state.cluster_just_fractured, self.cluster_excess,
                           self.candidate_count])

    def apply(self, solver, state, params) -> list:
        """Host part: split the candidate clusters if there are any (state updated in place).
        Returns the fracture events; `host_ms` is then its wall time [ms] after the candidate
        count came back (on a GPU: without the wait for the device step), else 0."""
        self.host_ms = 0.0
        if self.exhausted or int(self.candidate_count.numpy()[0]) == 0:
            return []
        t0 = time.perf_counter()
        try:
            return self._split(solver, state, params)
        finally:
            self.host_ms = 1e3 * (time.perf_counter() - t0)

    def _split(self, solver, state, params) -> list:
        m = self.model
        C = m.cluster_count
        excess = self.cluster_excess.numpy()[:C]
        idx = np.flatnonzero(excess > 0.0)
        stretch = solver.cluster_stretch.numpy()[:C]
        normals = solver.cluster_stretch_dir.numpy()[:C]
        candidates = [Candidate(int(c), normals[c].astype(np.float64), float(stretch[c]), float(excess[c]))
                      for c in idx]
        host = state.to_host(m)
        limit_p, limit_c, _ = (int(m.capacity_cap * n) for n in m.initial_counts)
        change = apply_fracture(m.topology, host["particle_q"].astype(np.float64), candidates,
                                outlier_threshold=float(params.fracture_outlier_threshold),
                                max_stretch=float(params.material_max_stretch),
                                min_cluster_size=int(params.fracture_min_cluster_size),
                                particle_capacity=limit_p, cluster_capacity=limit_c)
        if change.capacity_exhausted:
            warnings.warn("fracture buffers reached their cap: further fracture is disabled, simulation goes on",
                          RuntimeWarning, stacklevel=2)
            self.exhausted = True
        topo = change.topology
        new = {}
        for name in PARTICLE_FIELDS:
            new[name] = host[name].take(change.particle_source, axis=0)
        for name in CLUSTER_FIELDS:
            new[name] = host[name].take(change.cluster_source, axis=0)
        split = change.fractured_clusters
        if len(split):
            new["cluster_fracture_clock"][split] = 0.0
            if params.fracture_delay_repeated:
                new["cluster_just_fractured"][split] = 1
        labels = label_fragments(topo)
        ids, next_id = stable_fragment_ids(host["particle_fragment"], change.particle_source, labels,
                                           state.next_fragment_id)
        new["particle_fragment"] = ids.astype(np.int32)
        if not m.fits(topo):
            m.grow_to_fit(topo)
        m.upload(topo)
        state.load_host(m, new)
        state.next_fragment_id = next_id
        solver.fragment_count = int(labels.max()) + 1 if len(labels) else 0  # one id per label
        for ev in change.events:
            ev.step, ev.time = state.step, state.time
        solver.notify_model_changed()
        return change.events


def initial_fragments(topology) -> tuple[np.ndarray, int]:
    """Fragment ids of a fresh topology (connected pieces numbered from 0) and the next free id."""
    labels = label_fragments(topology)
    _, ids = np.unique(labels, return_inverse=True)
    return ids.astype(np.int32), int(ids.max()) + 1 if len(ids) else 0
