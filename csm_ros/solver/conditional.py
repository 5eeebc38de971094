"""`run_if`: device-side conditional work that needs no host round trip on the GPU.

Some passes of a step are exact no-ops when a device counter is zero (the contact pass with no
flagged cluster, a strain-limiting pass where the limit binds nowhere). Inside a captured graph
the skip is a conditional node (`wp.capture_if`); on the CPU reading the counter is free, so it
is skipped there too; a CUDA step launched eagerly (profiling, the steps right after a change)
runs the pass unconditionally instead of synchronising to read the counter - the result is the
same either way.
"""

from __future__ import annotations

from typing import Callable

import warp as wp


def run_if(condition: wp.array, fn: Callable[[], None]) -> None:
    """Run `fn` when ``condition[0] != 0`` (int32 device array); `fn` must be a no-op otherwise."""
    device = condition.device
    if device.is_cpu or device.is_capturing:
        wp.capture_if(condition, on_true=fn)
    else:
        fn()
