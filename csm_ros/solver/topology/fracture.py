"""The fracture stage: detection and the whole topology change on the device, inside the step.

`record` launches, inside the captured step and with no host round trip:

* every step: the per-step counters and one cluster pass (detection, the clusters' centres of
  mass, the outlier distance test);
* only with candidates (a device conditional): the selection, the splits and the crack clones;
* only where the outlier test found one (a device conditional): which memberships split off;
* only when something changed (a device conditional): outlier clones, culling of split halves,
  compaction, rest data, fragment labels and ids, the fracture events into a ring buffer.

`kernels/topology_change.py` and `kernels/pieces.py` hold the kernels and their order. At the
end of the step the event ring lies in pinned host memory on a GPU, where the kernels write it
(`step.mapped`), and the counters (with the live counts) travel in the step's row of the
solver's `mirror.StepMirror`; the solver hands each row to `adopt` once it has arrived (never
waiting for it between steps), and `resolve` waits only when the host asks for the latest step's
events or counts. A step whose changes would not fit the buffers changes nothing and records
what it needed; the solver grows the buffers before they fill (`Solver._prepare`, outside the
graph), up to the model's cap, past which fracture stops with a warning.

Several fractures in one step (decision 9): candidates are taken in decreasing excess (ties by
cluster id); a candidate sharing a particle with an already chosen one waits for the next step.
The NumPy implementation of the same change (`splitting.apply_fracture`) is the test oracle.
"""

from __future__ import annotations

import warnings

import numpy as np
import warp as wp

from csm_ros.solver.kernels import topology_change as tk
from csm_ros.solver.kernels.profile import profile_code
from csm_ros.solver.kernels.reductions import launch_per_cluster
from csm_ros.solver.kernels.scan import Scanner
from csm_ros.solver.step import host_threads
from csm_ros.solver.step.conditional import run_if
from csm_ros.solver.step.mapped import HostMapped
from csm_ros.solver.topology.splitting import RELATIVE_MIN_CLUSTER_MASS, FractureEvent

#: Event ring length bounds (the ring holds at least one step's worth of splits).
EVENT_RING_MIN, EVENT_RING_MAX = 256, 4096


class FractureStage:
    """Owns the scratch of the device topology change, the event ring and the host mirrors."""

    def __init__(self, model, state, pieces: int, resolve=None):
        self.model = model
        #: waits for every submitted step's row and adopts it (the solver's `resolve`)
        self._resolve_rows = resolve
        # the kernels and structs of the model's precision (the constants are the same in all)
        self.tk, self.pk = model.precision.kernels("topology_change"), model.precision.kernels("pieces")
        self.exhausted = False
        self.grown = 0  # buffer growths so far (`Solver._prepare`)
        self.needs = None
        self._last_head = 0
        self._results: dict[int, dict] = {}
        self._topology = state.topology
        self._persist = {tk.STEP: int(state.step), tk.NEXT_FRAGMENT: int(state.next_fragment_id),
                         tk.PIECES: int(pieces), tk.MULTI_PIECE: int(pieces > 1),
                         tk.REBUILD_REQUESTED: int(state.topology.lonely_count() > 0),
                         tk.LIVE_PARTICLES: state.particle_count, tk.LIVE_CLUSTERS: state.cluster_count,
                         tk.LIVE_MEMBERS: state.topology.membership_count}
        self._allocate()

    # -- buffers ------------------------------------------------------------------------------
    def _allocate(self) -> None:
        m, d, tk, pk = self.model, self.model.device, self.tk, self.pk
        real, vec3 = m.precision.real, m.precision.vec3
        N, C, K = m.capacities
        if not hasattr(self, "counters"):  # (the counters do not depend on the capacities: kept)
            self.counters = wp.zeros(tk.COUNTER_SLOTS, dtype=int, device=d)
            init = np.zeros(tk.COUNTER_SLOTS, np.int32)
            for slot, value in self._persist.items():
                init[slot] = value
            self.counters.assign(init)
            self.last_counters = init.copy()  # the counters of the last adopted step
        self.cluster_excess = wp.zeros(C, dtype=real, device=d)
        w = tk.Work()
        w.counters = self.counters
        w.excess = self.cluster_excess
        for name, dtype, n in (("status", int, C), ("parent", int, C), ("partner", int, C), ("com", wp.vec3d, C),
                               ("touched", int, C), ("new_count", int, C), ("new_mass", real, C),
                               ("new_rank", int, C), ("cluster_flag", int, C), ("cluster_value", int, C),
                               ("cluster_scan", int, C), ("cluster_scan2", int, C), ("event_location", vec3, C),
                               ("event_normal", vec3, C), ("plane_normal", vec3, C), ("event_stretch", real, C), ("event_rank", int, C), ("performed", int, C), ("cluster_dirty", int, C),
                               ("best", int, N), ("root", int, N), ("particle_flag", int, N), ("clone_flag", int, N),
                               ("split_member", int, N), ("particle_fast", int, N),
                               ("outlier_count", int, N), ("outlier_keep", int, N),
                               ("particle_value", int, N), ("particle_scan", int, N), ("particle_scan2", int, N),
                               ("particle_scale", real, N), ("member_rank", int, K), ("member_flag", int, K), ("member_outlier", int, K),
                               ("member_target", int, K)):
            setattr(w, name, wp.zeros(n, dtype=dtype, device=d))
        self.work = w
        # the compacted arrays (only the fields the compaction writes are buffer-sized)
        st, sr = tk.Members(), tk.Rows()
        sizes = {"member_particle": K, "member_cluster": K, "member_mass": K, "particle_members": K,
                 "member_rest_offset": K, "particle_offsets": N + 1, "particle_mass": N, "rest_positions": N,
                 "particle_radius": N, "particle_body": N, "cluster_offsets": C + 1, "cluster_body": C,
                 "cluster_mass": C, "cluster_mass64": C, "cluster_mq": C, "cluster_aqq_inv": C, "cluster_width": C,
                 "cluster_rank": C, "cluster_derived": C}
        for name, var in tk.Members.vars.items():
            setattr(st, name, wp.zeros(sizes.get(name, 0), dtype=var.type.dtype, device=d))
        for name, var in tk.Rows.vars.items():
            setattr(sr, name, wp.zeros(N if name in ("q", "qd", "flags", "fragment", "lineage") else C, dtype=var.type.dtype,
                                       device=d))
        self.staged_topology, self.staged_rows = st, sr
        g = pk.PieceWork()
        for name in ("link", "size", "best_size", "best_root", "fresh", "fresh_rank", "table"):
            setattr(g, name, wp.zeros(C, dtype=int, device=d))
        self.piece_work = g
        self.round_counter = wp.zeros(1, dtype=int, device=d)
        self.scan_total = wp.zeros(4, dtype=int, device=d)
        self.scanner = Scanner(max(N, C, K), d)
        ring = int(min(EVENT_RING_MAX, max(EVENT_RING_MIN, C)))
        # (written by the captured step where the host reads it: pinned host memory on CUDA, `step.mapped`)
        self._event_ring = HostMapped(ring, tk.Event, d)
        self.events = self._event_ring.device_array
        self._capacities = m.capacities

    def fit_capacity(self) -> None:
        """Reallocate for the model's current capacities (outside the captured step)."""
        if self._capacities != self.model.capacities:
            self._allocate()

    # -- the device part (inside the captured step) -------------------------------------------
    def record(self, solver, state, params) -> None:
        """Record the stage on the state's positions and F^p (csm: at the end of the step;
        reference_2016: after strain limiting, before its contacts and plastic commit,
        `Solver._fractures_in_substep`). The solver's uncommitted plastic state of the step
        travels with the clusters."""
        m, d, w, ta, tk = self.model, self.model.device, self.work, state.topology, self.tk
        N, C, K = m.capacities
        t = ta.struct()
        r = state.rows_struct()
        r.fp_new, r.hardening_new = solver._cluster_fp_new, solver._cluster_hardening_new
        x, fp = state.particle_q, state.cluster_fp
        wp.launch(tk.fracture_begin, dim=1, device=d, inputs=[self.counters, tk.PER_STEP_SLOTS, ta.active])
        profile = profile_code(params)
        threshold = float(params.fracture_outlier_threshold)
        threshold = threshold if np.isfinite(threshold) and threshold > 0.0 else 0.0
        reference = profile == tk.REFERENCE_2016

        def round_():
            launch_per_cluster(tk.cluster_centres, C, device=d,
                               inputs=[t, r, x, fp, solver.device_params.materials, threshold, solver.cluster_stretch,
                                       solver.device_params.step, int(self.exhausted), profile, w,
                                       solver.cluster_stretch_dir],
                               outputs=[])
            run_if(self.counters[tk.CANDIDATES:tk.CANDIDATES + 1],
                   lambda: self._split(solver, state, params, t, r, w, threshold, x, reference))
            run_if(self.counters[tk.OUTLIER_HINT:tk.OUTLIER_HINT + 1],
                   lambda: launch_per_cluster(tk.outlier_mark, C, device=d, inputs=[t, w], outputs=[]), graph_node=False)
            run_if(self.counters[tk.CHANGED:tk.CHANGED + 1], lambda: self._rebuild(state, params, t, r, w))

        round_()
        if reference:  # candidates a conflicting split deferred: split in turn, in further rounds

            def later_round():
                wp.launch(tk.next_round, dim=1, device=d, inputs=[self.counters, tk.PER_STEP_SLOTS])
                round_()
            host_threads.capture_while(self.counters[tk.DEFERRED:tk.DEFERRED + 1], later_round)
            wp.launch(tk.finish_rounds, dim=1, device=d, inputs=[self.counters])
        # the event ring where the host reads it (a copy only where pinned memory is not mapped),
        # before the step's mirror row (`Solver._run_device_step`): a row that has arrived has its events
        self._event_ring.download()

    def _split(self, solver, state, params, t, r, w, threshold: float, x, reference: bool) -> None:
        m, d, tk = self.model, self.model.device, self.tk
        N, C, K = m.capacities
        wp.launch(tk.selection_start, dim=1, device=d, inputs=[w])

        def round_():
            wp.launch(_zero_first, dim=1, device=d, inputs=[self.counters, tk.UNDECIDED])
            launch_per_cluster(tk.select_best, C, device=d, inputs=[t, w, int(reference)], outputs=[])
            launch_per_cluster(tk.select_decide, C, device=d,
                               inputs=[t, w, self.counters[tk.UNDECIDED:], int(reference)], outputs=[])
        host_threads.capture_while(self.counters[tk.UNDECIDED:tk.UNDECIDED + 1], round_)
        # (the passes cover the live rows, the scans stop at their counts: `_live_rows`)
        clusters, particles = self._live_rows(tk.LIVE_CLUSTERS), self._live_rows(tk.LIVE_PARTICLES)
        host_threads.launch(tk.chosen_flags, dim=C, device=d, inputs=[t, w])
        self.scanner.exclusive_scan(w.cluster_flag, w.cluster_scan, self.counters, tk.CHOSEN, live=clusters)
        if reference:  # the halves in the reference's order of processing
            host_threads.launch(tk.chosen_order, dim=C, device=d, inputs=[t, w])
        self.scanner.exclusive_scan(w.cluster_value, w.cluster_scan2, self.counters, tk.CLONE_BOUND, live=clusters)
        wp.launch(tk.split_fits, dim=1, device=d, inputs=[t, w, N, C])
        if reference:
            host_threads.launch(tk.defer_rejected, dim=C, device=d, inputs=[t, r, w])
        launch_per_cluster(tk.split_clusters, C, device=d,
                           inputs=[t, r, w, x, solver.cluster_stretch, solver.cluster_stretch_dir,
                                   solver.device_params.step, solver.device_params.materials, threshold],
                           outputs=[])
        launch_per_cluster(tk.clone_count, C, device=d, inputs=[t, x, w], outputs=[])
        self.scanner.exclusive_scan(w.clone_flag, w.particle_scan, self.counters, tk.CLONES, live=particles)
        launch_per_cluster(tk.clone_apply, C, device=d, inputs=[t, r, w], outputs=[])

    def _rebuild(self, state, params, t, r, w) -> None:
        m, d, tk, pk = self.model, self.model.device, self.tk, self.pk
        N, C, K = m.capacities
        st, sr, g = self.staged_topology, self.staged_rows, self.piece_work
        # culling of the halves this step's splits made (only a split changes a cluster)
        host_threads.launch(tk.cull_check, dim=C, device=d,
                  inputs=[t, w, int(params.fracture_min_cluster_size),
                          float(RELATIVE_MIN_CLUSTER_MASS * m.total_mass)])
        # outlier clones (marked by outlier_mark in a step whose outlier test found any)
        # (the live rows before the change, the split halves, the clones: `_live_rows`; the
        # outlier counts only where `outlier_mark` found any)
        clusters = self._live_rows(tk.LIVE_CLUSTERS)
        halves = self._live_rows(tk.LIVE_CLUSTERS, tk.CHOSEN)
        particles = self._live_rows(tk.LIVE_PARTICLES, tk.CLONES, tk.OUTLIERS)
        self.scanner.exclusive_scan(w.outlier_count, w.particle_scan, self.counters, tk.OUTLIERS,
                                    live=self._live_rows(tk.OUTLIER_ROWS))
        wp.launch(tk.outlier_fits, dim=1, device=d, inputs=[t, w, N])
        # which clusters and particles stay, and where they go
        self.scanner.exclusive_scan(w.performed, w.event_rank, self.scan_total, 0, live=clusters)
        self.scanner.exclusive_scan(w.cluster_flag, w.cluster_scan, self.counters, tk.KEPT_CLUSTERS, live=halves)
        self.scanner.exclusive_scan(w.cluster_value, w.cluster_scan2, self.counters, tk.KEPT_MEMBERS, live=halves)
        # outlier clones and which particles stay (after the culling's flags)
        host_threads.launch(tk.particle_keep, dim=N, device=d, inputs=[t, r, w])
        self.scanner.exclusive_scan(w.particle_flag, w.particle_scan, self.counters, tk.KEPT_PARTICLES, live=particles)
        self.scanner.exclusive_scan(w.particle_value, w.particle_scan2, self.scan_total, 1, live=particles)
        # compaction into the staged arrays, then back
        host_threads.launch(tk.scatter_clusters, dim=C, device=d, inputs=[t, r, w, st, sr])
        host_threads.launch(tk.scatter_members, dim=K, device=d, inputs=[t, w, st])
        host_threads.launch(tk.gather_particles, dim=N, device=d, inputs=[t, r, w, st, sr])
        host_threads.launch(tk.write_events, dim=C, device=d, inputs=[t, w, state.sim_time, self.events])
        wp.launch(tk.advance_event_head, dim=1, device=d, inputs=[w])
        host_threads.launch(tk.commit_particles, dim=N + 1, device=d, inputs=[t, r, st, sr, w])
        host_threads.launch(tk.commit_clusters, dim=C + 1, device=d, inputs=[t, r, st, sr, w])
        wp.launch(tk.commit_counts, dim=1, device=d, inputs=[t, w])
        launch_per_cluster(tk.rederive_clusters, C, device=d, inputs=[t, st, w], outputs=[])
        # fragments (over the new live rows: `commit_counts` wrote them into the counters too)
        host_threads.launch(pk.link_init, dim=C, device=d, inputs=[t, r, g, w])

        def link_round():
            wp.launch(pk.link_round_start, dim=1, device=d, inputs=[w])
            host_threads.launch(pk.link_hook, dim=N, device=d, inputs=[t, g, w])
            host_threads.launch(pk.link_compress, dim=C, device=d, inputs=[t, g])
        host_threads.capture_while(self.counters[tk.LINKING:tk.LINKING + 1], link_round)
        if wp.get_device(d).is_cpu:  # (runs of one piece, one atomic each: splits over the host threads)
            host_threads.launch(pk.piece_sizes_by_chunk, dim=-(-N // int(pk.PIECE_CHUNK)), device=d, inputs=[t, g])
        else:
            host_threads.launch(pk.piece_sizes, dim=N, device=d, inputs=[t, g])
        host_threads.launch(pk.piece_claims, dim=C, device=d, inputs=[t, r, g])
        host_threads.launch(pk.piece_winners, dim=C, device=d, inputs=[t, r, g])
        host_threads.launch(pk.piece_fresh, dim=C, device=d, inputs=[t, r, g, w])
        self.scanner.exclusive_scan(g.fresh, g.fresh_rank, self.scan_total, 2, live=self._live_rows(tk.LIVE_CLUSTERS))
        host_threads.launch(pk.piece_ids, dim=C, device=d, inputs=[t, r, g, w, state.piece_fragment])
        host_threads.launch(pk.piece_commit, dim=C, device=d,
                            inputs=[t, r, g, w, self.scan_total, 2, state.piece_fragment])
        host_threads.launch(pk.particle_fragments, dim=N, device=d, inputs=[t, r, g])

    def _live_rows(self, *slots: int) -> tuple:
        """A scan's live bound (`Scanner.exclusive_scan`): the sum of these counter slots, read on
        the device when the scan runs. The counters' live counts equal ``active`` from
        `fracture_begin` to `commit_counts` (which updates both); CHOSEN: the split halves,
        appended after the live clusters; CLONES, OUTLIERS: the clones, after the live particles.
        The passes whose flags a scan sums cover the same rows and leave the rows past them as
        they were."""
        return self.counters, slots

    # -- the host part (after the step) --------------------------------------------------------
    def step_submitted(self, state) -> None:
        """`state`'s step was launched: its live counts are pending until its row is adopted."""
        self._topology = state.topology
        self._topology.mark_pending(self)

    @property
    def host_events(self) -> wp.array:
        """The host array of the current event ring (a step's row is adopted with the ring its
        step wrote: a reallocation makes a new one while steps are in flight)."""
        return self._event_ring.host_array

    def adopt(self, step: int, counters: np.ndarray, host_events: wp.array | None = None) -> None:
        """Take in the counters of step `step` (its mirror row, in step order): the live counts,
        the new events (from `host_events`, default the current mirror), what a step that did
        not fit needed (`needs`, for `Solver` to grow the buffers)."""
        live = counters[[tk.LIVE_PARTICLES, tk.LIVE_CLUSTERS, tk.LIVE_MEMBERS]]
        self._topology.set_counts(live, counters[tk.CHANGED] > 0)
        events = self._drain(counters, self.host_events if host_events is None else host_events)
        need_p, need_c = int(counters[tk.NEED_PARTICLES]), int(counters[tk.NEED_CLUSTERS])
        if need_p or need_c:
            m = self.model
            self.needs = (max(need_p, m.particle_capacity), max(need_c, m.cluster_capacity), m.membership_capacity)
        self.last_counters = counters
        self._results[step] = {"events": events, "counters": counters}
        for old in [k for k in self._results if k < step - 16]:
            del self._results[old]

    def resolve(self) -> None:
        """Wait for every submitted step and adopt its counters (through the solver)."""
        if self._resolve_rows is not None:
            self._resolve_rows()

    def has_result(self, step: int) -> bool:
        """Whether step `step`'s row has been adopted (`result` then waits for nothing)."""
        return step in self._results

    def result(self, step: int) -> dict | None:
        """{"events": [FractureEvent], "counters": int array} of step `step` (waiting for it if
        its row has not been adopted yet); None once it is too old."""
        if step not in self._results:
            self.resolve()
        return self._results.get(step)

    def _drain(self, counters, host_events) -> list:
        head = int(counters[tk.EVENT_HEAD])
        ring = host_events.numpy()
        n = head - self._last_head
        out = []
        if n > len(ring):
            warnings.warn(f"{n - len(ring)} fracture events were overwritten before the host read them",
                          RuntimeWarning, stacklevel=3)
        for k in range(max(self._last_head, head - len(ring)), head):
            e = ring[k % len(ring)]
            out.append(FractureEvent(cluster=int(e["cluster"]), new_cluster=int(e["new_cluster"]),
                                     location=np.asarray(e["location"], np.float64),
                                     normal=np.asarray(e["normal"], np.float64), stretch=float(e["stretch"]),
                                     step=int(e["step"]), time=float(e["time"])))
        self._last_head = head
        return out

    def pieces(self) -> tuple[int, int]:
        """(live pieces, next unused fragment id) after the last submitted step (waits for it)."""
        self.resolve()
        c = self.last_counters
        return int(c[tk.PIECES]), int(c[tk.NEXT_FRAGMENT])

    @property
    def planes_dropped(self) -> int:
        """Split half-spaces not added to a full self-collision proxy so far (profile
        reference_2016; `kernels/reference_collision.py`), as of the last adopted step (no wait)."""
        return int(self.last_counters[tk.PLANES_DROPPED])

    @property
    def multi_piece(self) -> wp.array:
        """int [1] device flag: more than one piece (collisions look for contacts)."""
        return self.counters[tk.MULTI_PIECE:tk.MULTI_PIECE + 1]


@wp.kernel
def _zero_first(a: wp.array(dtype=int), slot: int):
    a[slot] = 0

