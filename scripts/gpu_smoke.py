"""Quick per-step timing of a synthetic 20k-particle body on every available device.

    python scripts/gpu_smoke.py [--particles 20000] [--clusters 100] [--steps 300]
"""

import argparse
import time

import numpy as np
import warp as wp

from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.topology.clustering import grid_clusters
from csm_ros.spec.scene import BodySpec, SceneSpec


def body(n, n_clusters):
    side = np.array([2.0, 0.5, 0.5])
    spacing = (np.prod(side) / n) ** (1 / 3)
    axes = [np.arange(-s / 2, s / 2, spacing) for s in side]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    cell = (np.prod(side) / n_clusters) ** (1 / 3)
    cs = grid_clusters(pts, np.full(len(pts), 0.01), cell, 1.0 * cell)
    return SceneSpec("smoke", [BodySpec("bar", pts, np.full(len(pts), 0.01), clusters=cs)])


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--particles", type=int, default=20000)
    ap.add_argument("--clusters", type=int, default=100)
    ap.add_argument("--steps", type=int, default=300)
    args = ap.parse_args()
    wp.init()
    scene = body(args.particles, args.clusters)
    devices = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])
    for plastic in (False, True):
        for dev in devices:
            over = {"solver.device": dev, "solver.constraint_iterations": 4, "solver.gravity": (0, 0, 0)}
            if plastic:
                over.update({"material.yield": 0.0, "material.flow_rate": 1.0})
            sim = Simulation(scene, scene_params(scene, overrides=over))
            sim.update_params(**{"solver.device": dev})
            for _ in range(5):
                sim.step()
            wp.synchronize_device(dev)
            steps = args.steps if dev != "cpu" else max(20, args.steps // 10)
            t = time.perf_counter()
            for _ in range(steps):
                sim.step()
            wp.synchronize_device(dev)
            ms = 1e3 * (time.perf_counter() - t) / steps
            print(f"device={dev} plastic={plastic} particles={sim.particle_count} clusters={sim.cluster_count} "
                  f"memberships={sim.state.topology.membership_count} ms/step={ms:.3f}", flush=True)


if __name__ == "__main__":
    main()
