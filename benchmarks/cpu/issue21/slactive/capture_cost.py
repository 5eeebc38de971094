"""Thread CPU time of capturing the strain-limiting stage of one substep as a CPU graph (what a
recapture after a buffer growth pays for it), the scene stepped 10 times; median of 5 captures
after 2. usage: python capture_cost.py SCENE"""
import sys, time, numpy as np, warp as wp
wp.config.quiet = True
from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.kernels.profile import REFERENCE_2016
from csm_ros.solver.step import host_threads
from csm_ros.solver.step import substep as sub
from csm_ros.solver.step.solver import profile_code
name = sys.argv[1]
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu")
for _ in range(10):
    sim.step()
sol, st = sim.solver, sim.state; t, p = st.topology, sol.params
prof = profile_code(p)
models = dict(cluster_model=[t.cluster_offsets, t.member_particle, t.member_mass, t.member_rest_offset, t.cluster_mass,
                             t.cluster_mass64, t.cluster_mq, t.cluster_aqq_inv], particle_model=[], goal_model=[])
s = sub.Substep(sol, st, 0, 1, prof, prof == REFERENCE_2016, 1 if sol.pipeline.plastic else 0, **models)
stage = sub.StrainLimit()
out = []
for _ in range(7):
    t0 = time.thread_time(); g = host_threads.capture("cpu", 1, lambda: stage.run(s)); out.append(time.thread_time() - t0)
print(name, "iterations", int(p.solver_constraint_iterations), "substeps", int(p.solver_substeps), f"capture of the strain-limit stage: median {1e3*np.median(out[2:]):.2f} ms")
