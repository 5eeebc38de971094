"""`run_if`: device-side conditional work that needs no host round trip on the GPU.

Some passes of a step are exact no-ops when a device counter is zero (the contact pass with no
flagged cluster, a strain-limiting pass where the limit binds nowhere). Inside a captured graph
the skip is a conditional node (`wp.capture_if`), or, for passes of one or two kernels, a
check of the counter at the start of the kernels (``graph_node=False``); on the CPU reading
the counter is free, so the pass is skipped there too; a CUDA step launched eagerly
(profiling, the steps right after a change) runs the pass unconditionally instead of
synchronising to read the counter - the result is the same either way.
"""

from __future__ import annotations

from typing import Callable

import warp as wp

from . import host_threads


def run_if(condition: wp.array, fn: Callable[[], None], *, graph_node: bool = True) -> None:
    """Run `fn` when ``condition[0] != 0`` (int32 device array); `fn` must be a no-op otherwise.

    With ``graph_node=False`` a CUDA graph launches `fn` unconditionally and its kernels must
    read the condition themselves and return at once: cheaper when `fn` is one or two
    launches (replacing strain limiting's conditional nodes by such launches saved about 6 us
    per node on an H100 with Warp 1.19, benchmarks/RESULTS.md); on the CPU `fn` is still
    skipped from the host.
    """
    device = condition.device
    if device.is_cpu:
        host_threads.run_if(condition, fn)  # (every host thread's graph: the same conditional)
    elif device.is_capturing and graph_node:
        wp.capture_if(condition, on_true=fn)
    else:
        fn()
