"""How much of strain limiting's work the sparse iterations do (issue 21), one core, eager steps:
per scene, the clusters that bind per iteration (the counts), the cluster computations and the
particle sums the per-iteration form does, as fractions of what every iteration dense does.
usage: python count3.py SCENE WARMUP STEPS"""
import sys
import numpy as np
import warp as wp
wp.config.quiet = True
from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.bench.provenance import git_commit
from csm_ros.solver.step import host_threads
name, warm, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
scene, _ = load_bench_scene(name)
sim, _ = build_simulation(scene, "cpu")
for _ in range(warm):
    sim.step()
sim.solver.use_graph, sim.solver._graph = False, None
tot = dict(cluster_runs=0, clusters_computed=0, clusters_dense=0, particle_parts=0, particles_summed=0,
           particles_dense=0, bound=[], sparse_iterations=0, iterations=0)
orig = host_threads.launch
def launch(kernel, *a, **k):
    key = getattr(kernel, "key", "")
    if key.startswith("strain_limit_iteration") or key.startswith("strain_limit_touched") or key.startswith("strain_limit_finish"):
        names = [x.label for x in kernel.adj.args]
        args = dict(zip(names, list(k.get("inputs", [])) + list(k.get("outputs", []))))
        t = sim.state.topology
        P, C, _ = (int(v) for v in t.active.numpy())
        if key.startswith("strain_limit_iteration"):
            tot["iterations"] += 1
            tot["clusters_dense"] += C
            nth, counts, modes = args["nth"], args["counts"].numpy(), args["modes"].numpy()
            few = lambda n: n > 0 and 8 * n < 7 * C  # (strain_limit.few_bound)
            mode = int(args["hint"].numpy()[0]) if nth == 0 else int(few(int(counts[nth - 1])))
            select = nth > 0 and mode and modes[3 * (nth - 1) + 1]  # (strain_limit.limit_mode)
            if args["sparse"] and select:
                off = t.cluster_offsets.numpy()[: C + 1]; mp = t.member_particle.numpy()
                mv, bd = args["moved"].numpy(), args["bound"].numpy()
                tot["clusters_computed"] += sum(1 for c in range(C) if bd[c] or mv[mp[off[c]:off[c + 1]]].any())
            else:
                tot["clusters_computed"] += C
            tot["sparse_iterations"] += int(bool(args["sparse"]) and bool(mode))
        elif key.startswith("strain_limit_touched"):
            if int(args["binding"].numpy()[0]):
                tot["particle_parts"] += 1; tot["particles_dense"] += P
                tot["particles_summed"] += int((args["touched"].numpy()[:P] != 0).sum())
        else:
            if int(args["binding"].numpy()[0]):
                tot["particle_parts"] += 1; tot["particles_dense"] += P; tot["particles_summed"] += P
    out = orig(kernel, *a, **k)
    if key.startswith("strain_limit_iteration"):
        tot["bound"].append(int(k["outputs"][-1].numpy()[0]))
    return out
host_threads.launch = launch
for _ in range(steps):
    sim.step()
C = int(sim.state.topology.active.numpy()[1])
b = np.array(tot["bound"])
print(f"{name} (commit {str(git_commit().get('commit'))[:7]}, steps {warm}..{warm + steps}): {C} live clusters at the end; "
      f"{tot['iterations']} iterations run ({tot['sparse_iterations']} sparse), clusters binding per iteration run: "
      f"mean {b.mean():.1f}, median {np.median(b):.0f}, max {b.max()}; cluster computations {tot['clusters_computed']} of "
      f"{tot['clusters_dense']} ({tot['clusters_computed'] / tot['clusters_dense']:.2f}); particle sums "
      f"{tot['particles_summed']} of {tot['particles_dense']} ({tot['particles_summed'] / max(tot['particles_dense'], 1):.2f})")
