"""Block-wide reductions over a cluster's members (`@wp.func`), and how cluster kernels launch.

A cluster kernel runs one thread *block* per cluster: launched with `launch_per_cluster`, it
reads ``c, lane = wp.tid()``, walks the cluster's members ``start + lane, start + lane + nb,
...`` (``nb = wp.block_dim()``), and combines the per-lane partial sums with `block_sum` (a
shared-memory tree reduction, the same order every run: deterministic). On CUDA that spreads
the 100-1000 members of a cluster over `CLUSTER_BLOCK` threads instead of one thread walking
them all; on the CPU Warp runs blocks one lane wide (unless `warp.config.enable_cpu_blocks`),
so the loop is the plain serial sum.

Every lane must reach every `block_sum` (no early return before it); results are the same in
all lanes, and lane 0 writes the outputs.
"""

from typing import Any

import warp as wp

#: Threads per cluster on CUDA (clusters hold about 100-1200 memberships; the bundled scenes
#: 340-1070 at load). 256 did not beat it by more than the noise of one H200 call (bar -9 %,
#: twisting_bar_fracture -3 %, broken_heart -2 %, fracturing_ball +6 % by the mean; benchmarks/RESULTS.md).
CLUSTER_BLOCK = 128


@wp.func
def block_sum(value: Any):
    """Sum of `value` (scalar, vector or matrix) over the lanes of the block, in every lane."""
    return wp.tile_sum(wp.tile(value, preserve_type=True))[0]


@wp.func
def block_max(value: float):
    """Largest `value` over the lanes of the block, in every lane."""
    return wp.tile_max(wp.tile(value))[0]


def launch_per_cluster(kernel, clusters: int, inputs, outputs, device) -> None:
    """Launch a cluster kernel with one block of `CLUSTER_BLOCK` lanes per cluster (on the CPU:
    over the live clusters, split over the host threads, `host_threads.launch`)."""
    from csm_ros.solver.step.host_threads import launch  # noqa: PLC0415 (the kernel package imports no host module at load)
    launch(kernel, [int(clusters)], inputs=inputs, outputs=outputs, device=device, block_dim=CLUSTER_BLOCK)
