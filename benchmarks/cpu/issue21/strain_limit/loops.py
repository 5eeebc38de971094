"""Cost of strain limiting's passes on a warmed-up scene, one core (issue 21).

usage: PYTHONPATH=. python benchmarks/cpu/issue21/strain_limit/loops.py [SCENE] [--before]

Builds SCENE (default ref:fracturingBall) on the CPU, steps it 60 times, runs the matching pass
and the goal integration of the next substep, and then times, as captured CPU graphs replayed
60 times (the minimum is kept), each of: the whole strain-limiting stage
of a substep (the positions restored before each run), one cluster part (first iteration of a
substep and a later one), the frame walk alone (`cluster_frame`) and one particle part. Every
graph but the whole stage's holds 4 repetitions; ms per repetition, in CPU time of the calling
thread (a CPU graph replays on it), so that time slices taken by other processes on a shared
core do not count. ``--before``: the kernel signatures of main before
the change (2e1e7c3..1b7fc22: `LimitClusters` structs, no start offsets; the material rows and
`Substep.dt_ratio` of before 520ae67 are taken where they exist). A record of how the numbers of
RESULTS.md "Issue 21: strain limiting" were taken: it calls the kernels with the signatures of
commits up to de4a519 (later ones read h and the relaxation from the step row).
"""
import sys
import time

import warp as wp

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.kernels.active import CLUSTERS
from csm_ros.solver.kernels.profile import REFERENCE_2016
from csm_ros.solver.kernels.reductions import launch_per_cluster
from csm_ros.solver.kernels.shape_matching import cluster_frame
from csm_ros.solver.step import host_threads
from csm_ros.solver.step import substep as sub
from csm_ros.solver.step.solver import profile_code

wp.config.quiet = True
REPS, TRIES = 4, 60


@wp.kernel
def frame_only(active: wp.array(dtype=int), cluster_offsets: wp.array(dtype=int), member_particle: wp.array(dtype=int),
               member_mass: wp.array(dtype=float), member_rest_offset: wp.array(dtype=wp.vec3),
               cluster_mass: wp.array(dtype=float), cluster_mass64: wp.array(dtype=wp.float64),
               cluster_mq: wp.array(dtype=wp.vec3d), cluster_aqq_inv: wp.array(dtype=wp.mat33),
               x: wp.array(dtype=wp.vec3), out: wp.array(dtype=wp.vec3d)):
    c, lane = wp.tid()
    if c >= active[CLUSTERS]:
        return
    com, apq, qbar = cluster_frame(c, lane, cluster_offsets, member_particle, member_mass, member_rest_offset,
                                   cluster_mass64, cluster_mq, x)
    if lane == 0:
        out[c] = com + wp.vec3d(wp.vec3(apq[0, 0], apq[1, 1], apq[2, 2]))


def timed(graph, reps: int = REPS) -> float:
    out = []
    for _ in range(TRIES):
        t0 = time.thread_time()
        host_threads.capture_launch(graph)
        wp.synchronize()
        out.append(time.thread_time() - t0)
    return min(out) * 1e3 / reps


def main() -> None:
    args = [a for a in sys.argv[1:] if not a.startswith("--")]
    before = "--before" in sys.argv
    scene, _ = load_bench_scene(args[0] if args else "ref:fracturingBall")
    sim, _ = build_simulation(scene, "cpu")
    for _ in range(60):
        sim.step()
    sol, st = sim.solver, sim.state
    t, p, m = st.topology, sol.params, sol.model
    n_sub = int(p.solver_substeps)
    h = float(p.solver_dt) / n_sub
    prof = profile_code(p)
    ref = prof == REFERENCE_2016
    materials = sol.device_params.materials if hasattr(sol, "device_params") else sol.materials.rows
    models = dict(
        cluster_model=[t.cluster_offsets, t.member_particle, t.member_mass, t.member_rest_offset, t.cluster_mass,
                       t.cluster_mass64, t.cluster_mq, t.cluster_aqq_inv],
        particle_model=[t.particle_offsets, t.particle_members, t.member_cluster, t.member_share,
                        t.member_rest_offset],
        goal_model=[t.particle_offsets, t.particle_members, t.member_cluster, t.member_mass, t.member_rest_offset,
                    t.particle_mass])
    extra = {}
    if "dt_ratio" in sub.Substep.__dataclass_fields__:  # (before 520ae67)
        from csm_ros.solver.step.solver import substep_ratio  # noqa: PLC0415
        extra["dt_ratio"] = 1.0 if ref else substep_ratio(p)
    s = sub.Substep(sol, st, 0, n_sub, h, h, prof, ref, plastic=1 if sol.pipeline.plastic else 0, **extra, **models)
    sub.MatchClusters().run(s)
    sub.IntegrateGoals().run(s)
    saved = [wp.clone(a) for a in (st.particle_q, sol._x_corr)]

    def restore():
        wp.copy(st.particle_q, saved[0])
        wp.copy(sol._x_corr, saved[1])

    stage = sub.StrainLimit()
    slk = s.kernels("strain_limit")
    binding = sol._strain_binding
    xs = ([st.particle_q, sol._x_corr], [sol._sl_x, sol._sl_x_corr])
    width_mat = [t.cluster_width, st.particle_qd, s.h, st.cluster_fp, s.plastic, st.particle_flags,
                 t.cluster_body, materials, float(p.solver_relaxation)]

    def whole():  # (one repetition: a graph that outlasts a time slice of the shared machine is always cut)
        restore()
        stage.run(s)

    if before:
        sets = [[limit] for limit in sol._limit_clusters]

        def cluster_part(first):
            for _ in range(REPS):
                launch_per_cluster(slk.strain_limit_iteration, m.cluster_capacity, device=m.device,
                                   inputs=[t.active] + s.cluster_model + s.particle_model[:4] + width_mat
                                   + [0, s.profile] + sets[0] + xs[0],
                                   outputs=xs[0] + sets[0] + [binding[0:1]])

        def particle_part():
            for _ in range(REPS):
                host_threads.launch(slk.strain_limit_finish, dim=m.particle_capacity, device=m.device,
                                    inputs=[t.active] + s.particle_model + [t.cluster_width] + sets[0]
                                    + [binding[0:1], 1, st.particle_flags, st.particle_qd, s.h, t.cluster_body,
                                       materials, float(p.solver_relaxation), s.profile] + xs[0] + xs[1],
                                    outputs=list(xs[1]))
    else:
        corr = sol._limit_corrections
        start = [sol._limit_start_offset, sol._limit_spin_map, sol._limit_start_lever, sol._limit_start_ready]

        def cluster_part(first):
            for _ in range(REPS):
                launch_per_cluster(slk.strain_limit_iteration, m.cluster_capacity, device=m.device,
                                   inputs=[t.active] + s.cluster_model + [t.particle_offsets, t.particle_members,
                                                                          t.member_share] + width_mat
                                   + [0, first, s.profile, corr[0]] + xs[0],
                                   outputs=xs[0] + [corr[0]] + start + [binding[0:1]])

        def particle_part():
            for _ in range(REPS):
                host_threads.launch(slk.strain_limit_finish, dim=m.particle_capacity, device=m.device,
                                    inputs=[t.active, t.particle_offsets, t.particle_members, corr[0], binding[0:1], 1,
                                            st.particle_flags, float(p.solver_relaxation), s.profile]
                                    + xs[0] + xs[1],
                                    outputs=list(xs[1]))

    def frame():
        for _ in range(REPS):
            launch_per_cluster(frame_only, m.cluster_capacity, device=m.device,
                               inputs=[t.active] + s.cluster_model + [st.particle_q], outputs=[sol._cluster_com])

    g_whole = host_threads.capture("cpu", 1, whole)
    g_restore = host_threads.capture("cpu", 1, restore)
    restore()
    graphs = {"cluster part, first": host_threads.capture("cpu", 1, lambda: cluster_part(1)),
              "cluster part, later": host_threads.capture("cpu", 1, lambda: cluster_part(0)),
              "frame walk alone": host_threads.capture("cpu", 1, frame),
              "particle part": host_threads.capture("cpu", 1, particle_part)}
    print(f"# {t.particle_count} particles, {t.cluster_count} clusters, {int(t.active.numpy()[2])} memberships, "
          f"{int(p.solver_constraint_iterations)} iterations, {n_sub} substep(s)")
    print(f"strain-limiting stage per substep: {timed(g_whole, 1) - timed(g_restore, 1):.3f} ms")
    for name, g in graphs.items():
        print(f"{name}: {timed(g):.4f} ms")


if __name__ == "__main__":
    main()
