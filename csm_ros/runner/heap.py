"""The Python heap of a long-running simulation loop (the node's simulation thread, the
benchmarks).

Python's cyclic garbage collector runs a full collection (generation 2) every so often; it
walks every tracked object, about 250,000 once a scene is loaded and its step captured, and
took 49-102 ms inside replayed steps of broken_heart (benchmarks/cpu/issue21/onegraph:
gc_pause.py), while the step itself takes about 3 ms. `settle` collects once and then freezes
every live object (``gc.freeze``: moved to a permanent generation that collections skip), so
later full collections walk only what was allocated since. Frozen objects are still freed by
reference counting when they become unreachable; only reference cycles among them would stay.

Two moments: a scene's load (`settle` full: every generation, 80-160 ms for broken_heart on the
2-core EPYC, where no frame is due yet), and each capture of its step (`settle` young: a
collection of the two younger generations, then the freeze, 2 ms, where the full one still
walked the capture's objects for 32-90 ms, longer than a 60 Hz frame, between frames). Cyclic
garbage that reached the oldest generation since the last settle is frozen with the rest
instead of freed: the little a capture leaves.
"""

from __future__ import annotations

import gc


def settle(full: bool = True) -> None:
    """Collect garbage (every generation; ``full`` False: the two younger ones) and freeze what
    is left (call between steps, where a pause costs no step: full after a scene's set-up,
    young after a capture)."""
    gc.collect(2 if full else 1)
    gc.freeze()
