"""Device-to-host staging of the per-particle output arrays.

On CUDA the copies go into pinned host buffers, enqueued asynchronously on the device's
stream behind the step; `PointStaging.begin` returns at once and `finish` waits on a CUDA
event, so the node can publish the clock and events while the copy runs. On the CPU the
arrays are read in place (no copy). Nothing is launched or copied unless the node asks, which
it does only when `points` has subscribers.
"""

from __future__ import annotations

import numpy as np
import warp as wp


class PointStaging:
    """Reusable pinned buffers for positions [m], fragment, cluster and strain of N particles."""

    def __init__(self):
        self._device = None
        self._capacity = 0
        self._host: dict[str, wp.array] = {}
        self._event = None
        self._pending: tuple | None = None

    def _ensure(self, device, n: int, sources: dict[str, wp.array]) -> None:
        same_types = all(k in self._host and self._host[k].dtype == a.dtype for k, a in sources.items())
        if device == self._device and n <= self._capacity and same_types:
            return
        cap = max(n, int(self._capacity * 1.5) if device == self._device else n, 1)
        self._host = {k: wp.empty(cap, dtype=a.dtype, device="cpu", pinned=True) for k, a in sources.items()}
        self._event = wp.Event(device)
        self._device, self._capacity = device, cap

    def begin(self, sim) -> None:
        """Start copying the live rows of `sim`'s output arrays to the host."""
        n = int(sim.particle_count)
        sources = sim.output_arrays()
        device = wp.get_device(sim.device)
        if not device.is_cuda or n == 0:
            self._pending = ("host", n, sources)
            return
        self._ensure(device, n, sources)
        for k, src in sources.items():
            wp.copy(self._host[k], src, count=n)
        device.stream.record_event(self._event)
        self._pending = ("pinned", n, self._host)

    def finish(self) -> dict[str, np.ndarray]:
        """Wait for the copies of `begin` and return host views: positions float32 [N, 3]
        (float64 in float64 precision), fragment int32 [N], cluster int32 [N], strain float32 [N] (or float64) (valid until the next `begin`)."""
        if self._pending is None:
            raise RuntimeError("finish() without begin()")
        kind, n, arrays = self._pending
        self._pending = None
        if kind == "pinned":
            wp.synchronize_event(self._event)
        out = {k: a.numpy()[:n] for k, a in arrays.items()}
        out["positions"] = out["positions"].reshape(n, 3)
        return out
