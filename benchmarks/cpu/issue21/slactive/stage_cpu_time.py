"""Thread CPU time of the strain-limiting stage alone (issue 21): the scene stepped WARMUP
steps, then for each of STATES consecutive steps the matching and goal passes of its last
substep run once, and the strain-limiting stage (as the step runs it: per-iteration form on the
CPU) is captured as a CPU graph and replayed 40 times, the positions, corrections and counts
restored before each run (the restore's own graph timed apart and subtracted); median and
minimum, ms per substep, in CPU time of the calling thread (one host thread: run under
``taskset -c 1``). usage: python stage_cpu_time.py SCENE WARMUP [STATES]"""
import sys, time
import numpy as np
import warp as wp
wp.config.quiet = True
from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.bench.provenance import git_commit
from csm_ros.solver.kernels.profile import REFERENCE_2016
from csm_ros.solver.step import host_threads
from csm_ros.solver.step import substep as sub
from csm_ros.solver.step.solver import profile_code

name, warm = sys.argv[1], int(sys.argv[2]); states = int(sys.argv[3]) if len(sys.argv) > 3 else 5
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu")
for _ in range(warm):
    sim.step()
res = []
for k in range(states):
    sim.step()
    sol, st = sim.solver, sim.state
    t, p = st.topology, sol.params
    prof = profile_code(p)
    models = dict(
        cluster_model=[t.cluster_offsets, t.member_particle, t.member_mass, t.member_rest_offset, t.cluster_mass,
                       t.cluster_mass64, t.cluster_mq, t.cluster_aqq_inv],
        particle_model=[t.particle_offsets, t.particle_members, t.member_cluster, t.member_share, t.member_rest_offset],
        goal_model=[t.particle_offsets, t.particle_members, t.member_cluster, t.member_mass, t.member_rest_offset,
                    t.particle_mass])
    n_sub = int(p.solver_substeps)
    s = sub.Substep(sol, st, n_sub - 1, n_sub, prof, prof == REFERENCE_2016, 1 if sol.pipeline.plastic else 0, **models)
    x_save, v_save = wp.clone(st.particle_q), wp.clone(st.particle_qd)
    sub.MatchClusters().run(s)
    sub.IntegrateGoals().run(s)
    saved = [wp.clone(a) for a in (st.particle_q, sol._x_corr)]
    stage = sub.StrainLimit()
    def restore():
        wp.copy(st.particle_q, saved[0]); wp.copy(sol._x_corr, saved[1]); sol._strain_binding.zero_()
    def whole():
        restore(); stage.run(s)
    g_whole = host_threads.capture("cpu", 1, whole)
    g_restore = host_threads.capture("cpu", 1, restore)
    def timed(g, tries=40):
        out = []
        for _ in range(tries):
            t0 = time.thread_time(); host_threads.capture_launch(g); wp.synchronize(); out.append(time.thread_time() - t0)
        return 1e3 * np.median(out), 1e3 * min(out)
    w, r = timed(g_whole), timed(g_restore)
    res.append((w[0] - r[0], w[1] - r[1]))
    wp.copy(st.particle_q, x_save); wp.copy(st.particle_qd, v_save)
print(f"{name} commit {str(git_commit().get('commit'))[:7]} after {warm}: strain-limit stage ms per substep (median, min over 40 replays) "
      + "; ".join(f"{a:.3f}/{b:.3f}" for a, b in res) + f"; mean of medians {np.mean([a for a, _ in res]):.3f}")
