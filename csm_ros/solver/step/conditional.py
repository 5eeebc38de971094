"""`run_if`: device-side conditional work that needs no host round trip on the GPU.

Some passes of a step are exact no-ops when a device counter is zero (the contact pass with no
flagged cluster, a strain-limiting pass where the limit binds nowhere). Inside a captured graph
the skip is a conditional node (`wp.capture_if`), or, for passes of one or two kernels, a
check of the counter at the start of the kernels (``graph_node=False``); on the CPU reading
the counter is free, so the pass is skipped there too. A CUDA step launched eagerly
(profiling, the steps right after a change) takes the branch the graph would take: it reads the
counter (a synchronisation, in the rare eager steps) rather than running the pass
unconditionally, because a pass that is not an exact no-op (the topology rebuild rewrites the
rest data at round-off) would make a GPU trajectory depend on when parameters changed.
"""

from __future__ import annotations

from contextlib import contextmanager
from typing import Callable

import warp as wp

from csm_ros.solver.step import host_threads

_as_on_cuda = 0  # > 0 inside `as_on_cuda`


@contextmanager
def as_on_cuda():
    """Inside, a CPU step runs the ``graph_node=False`` bodies unconditionally, as a CUDA step
    does (an exact no-op when their condition is 0): the launch sequence of a CPU step is then
    the one a CUDA graph records (`csm_ros.bench.launches`)."""
    global _as_on_cuda
    _as_on_cuda += 1
    try:
        yield
    finally:
        _as_on_cuda -= 1


def run_if(condition: wp.array, fn: Callable[[], None], *, graph_node: bool = True) -> None:
    """Run `fn` when ``condition[0] != 0`` (int32 device array).

    With ``graph_node=False`` a CUDA step launches `fn` unconditionally and its kernels must
    read the condition themselves and return at once (then `fn` is an exact no-op when the
    condition is 0): cheaper when `fn` is one or two launches (replacing strain limiting's
    conditional nodes by such launches saved about 6 us per node on an H100 with Warp 1.19,
    benchmarks/RESULTS.md); on the CPU `fn` is still skipped from the host. With
    ``graph_node=True`` (the default) an eager CUDA step reads the condition and takes the
    graph's branch (`wp.capture_if` outside a capture).
    """
    device = condition.device
    if device.is_cpu and not (_as_on_cuda and not graph_node):
        host_threads.run_if(condition, fn)  # (every host thread's graph: the same conditional)
    elif graph_node:
        wp.capture_if(condition, on_true=fn)  # (a graph node while capturing, else the branch taken)
    else:
        fn()
