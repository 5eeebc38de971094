"""SHA-256 of the final particle positions and velocities of bundled scenes, per thread count.

    python state_hash.py SCENE:STEPS[,SCENE:STEPS...] THREADS[,THREADS...] [--split-small] [--float64]

Steps each scene from its start on the CPU with ``solver.cpu_threads`` = each of THREADS (the
step captured as usual, so more than one thread runs the threaded graph) and prints one line
per (scene, threads): the hash of ``positions()`` [m] and ``velocities()`` [m/s] (float32
bytes, [particles, 3] each), the live particle and cluster counts and the fractures. Compare
the lines of two commits, or of two thread counts: equal hashes mean bit-identical states.
`--split-small` lowers `host_threads`' thresholds (as the thread-invariance tests do) so that
scenes below `SERIAL_BELOW_PARTICLES` run threaded and every pass of a few hundred rows splits;
`--float64` steps with ``solver.precision`` float64 (the hash then covers float64 bytes). The
first lines of `state_hashes.txt` predate the precision in the output (all float32).
"""

import hashlib
import sys

import numpy as np
import warp as wp

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.step import host_threads


def state_hash(scene_name: str, steps: int, threads: int, precision: str = "float32") -> str:
    scene, _ = load_bench_scene(scene_name)
    sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": threads, "solver.precision": precision})
    fractures = sum(len(sim.step().fractures) for _ in range(steps))
    h = hashlib.sha256()
    for a in (sim.positions(), sim.velocities()):
        h.update(np.ascontiguousarray(a, dtype=np.float64 if precision == "float64" else np.float32).tobytes())
    return (f"{scene_name} steps={steps} threads={threads} {precision} sha256={h.hexdigest()[:16]} "
            f"particles={sim.particle_count} clusters={sim.cluster_count} fractures={fractures}")


def main(argv: list) -> None:
    wp.config.quiet = True
    precision = "float64" if "--float64" in argv else "float32"
    argv = [a for a in argv if a != "--float64"]
    if "--split-small" in argv:
        argv = [a for a in argv if a != "--split-small"]
        host_threads.PARTICLES_PER_THREAD = 1
        host_threads.SERIAL_BELOW_PARTICLES = 0
        host_threads.MIN_ROWS_PER_PART = 64
    for item in argv[0].split(","):
        name, steps = item.split(":")
        for t in argv[1].split(","):
            print(state_hash(name, int(steps), int(t), precision), flush=True)


if __name__ == "__main__":
    main(sys.argv[1:])
