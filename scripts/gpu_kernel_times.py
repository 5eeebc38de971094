"""Per-kernel device time of eager steps on a CUDA device (Warp's CUDA activity timing), for
finding where a GPU step spends its time; a replayed graph runs the same kernels.

    python scripts/gpu_kernel_times.py [--device cuda:0] [--steps 10] [--cluster-block N] [SCENE[:WARMUP] ...]

Default scenes: broken_heart:60 twisting_bar_fracture:200 fracturing_ball:60 bar:20 (the
warm-up steps bring each into its typical state: torn, fracturing, shattered, stretched).
Prints, per scene, device time per step and the kernels that take the most of it.
"""

import argparse
import collections

import warp as wp

from csm_ros.bench.speed import build_simulation, load_bench_scene

DEFAULT = ["broken_heart:60", "twisting_bar_fracture:200", "fracturing_ball:60", "bar:20"]


def kernel_times(scene_name: str, device: str, warmup: int, steps: int, top: int = 14) -> str:
    scene, _ = load_bench_scene(scene_name)
    sim, _ = build_simulation(scene, device)
    for _ in range(warmup):
        sim.step()
    sim.solver.use_graph = False  # (the captured graph dropped: the kernels are timed by name)
    wp.synchronize()
    wp.timing_begin(cuda_filter=wp.TIMING_ALL)
    for _ in range(steps):
        sim.step()
    wp.synchronize()
    agg = collections.defaultdict(lambda: [0, 0.0])
    for r in wp.timing_end():
        row = agg[r.name.split("_cuda_kernel")[0][:60]]
        row[0] += 1
        row[1] += r.elapsed
    total = sum(ms for _, ms in agg.values())
    lines = [f"== {scene_name} on {device}: {total / steps:.3f} ms device time per step "
             f"({sum(n for n, _ in agg.values()) / steps:.0f} activities per step, {steps} eager steps "
             f"after {warmup}, {sim.particle_count} particles, {sim.cluster_count} clusters)"]
    for name, (n, ms) in sorted(agg.items(), key=lambda kv: -kv[1][1])[:top]:
        lines.append(f"  {name:60s} {n / steps:6.1f}/step {1e3 * ms / n:8.2f} us each {ms / steps:7.4f} ms/step "
                     f"{100 * ms / total if total else 0:5.1f} %")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", default=DEFAULT, help="SCENE[:WARMUP_STEPS]")
    ap.add_argument("--device", default="cuda:0")
    ap.add_argument("--steps", type=int, default=10)
    ap.add_argument("--cluster-block", type=int, default=None,
                    help="threads per cluster of the cluster kernels (default: reductions.CLUSTER_BLOCK)")
    args = ap.parse_args()
    if args.cluster_block:
        from csm_ros.solver.kernels import reductions

        reductions.CLUSTER_BLOCK = args.cluster_block  # (read at every cluster-kernel launch)
    if not wp.get_device(args.device).is_cuda:
        raise SystemExit(f"{args.device}: CUDA activity timing needs a CUDA device")
    for item in args.scenes:
        name, _, warm = item.partition(":")
        print(kernel_times(name, args.device, int(warm or 20), args.steps), flush=True)


if __name__ == "__main__":
    main()
