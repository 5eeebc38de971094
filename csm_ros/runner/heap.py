"""The Python heap of a long-running simulation loop (the node's simulation thread, the
benchmarks).

Python's cyclic garbage collector runs a full collection (generation 2) every so often; it
walks every tracked object, about 250,000 once a scene is loaded and its step captured, and
took 49-102 ms inside replayed steps of broken_heart (benchmarks/cpu/issue21/onegraph:
gc_pause.py), while the step itself takes about 3 ms. `settle` collects once and then freezes
every live object (``gc.freeze``: moved to a permanent generation that collections skip), so
later full collections walk only what was allocated since. Frozen objects are still freed by
reference counting when they become unreachable; only reference cycles among them would stay.
"""

from __future__ import annotations

import gc


def settle() -> None:
    """Collect garbage once and freeze what is left (call after a scene's set-up or capture,
    between steps, where a pause costs no step)."""
    gc.collect()
    gc.freeze()
