"""Device-to-host staging of the published particles.

`CloudStaging` (what the node uses): the cloud is packed on the device into its wire layout
(`Simulation.packed_points`, one launch) and comes over in one asynchronous copy into a pinned
buffer; `finish` hands back its bytes, ready to be the message's data. `PointStaging`: the four
per-particle arrays, copied one by one (for consumers that want the fields).

On CUDA the copies go into pinned host buffers, enqueued asynchronously on the device's
stream behind the step; `PointStaging.begin` returns at once and `finish` waits on a CUDA
event, so the node can publish the clock and events while the copy runs. On the CPU the
arrays are read in place (no copy). Nothing is launched or copied unless the node asks, which
it does only when `points` has subscribers.
"""

from __future__ import annotations

import numpy as np
import warp as wp


class CloudStaging:
    """A reusable pinned buffer for the packed cloud (28 bytes a particle).

    `begin` enqueues the packing and the copy behind the step and returns: nothing on the host
    waits for the step there (the packing kernel reads the live count on the device, and the
    copy covers the capacity). `finish` waits for the copy and only then reads the live count,
    which by then costs no further wait."""

    def __init__(self, palette: np.ndarray):
        self._palette = np.asarray(palette, "<u4")
        self._host = None
        self._host_mask = None
        self._event = None
        self._pending: tuple | None = None

    def begin(self, sim, mask: wp.array | None = None) -> None:
        """Pack `sim`'s live particles on its device and start their copy to the host; `mask`:
        an optional int device array [>= N] (e.g. `sensors.surface.SurfaceSelector.flags`), only
        the particles whose entry is nonzero are kept (selected on the host, after the copy)."""
        packed = sim.packed_points(self._palette)
        device = wp.get_device(sim.device)
        if not device.is_cuda:
            self._pending = ("host", sim, packed, mask)
            return
        rows = packed.shape[0]
        if self._host is None or self._host.shape[0] < rows or self._host.dtype != packed.dtype \
                or self._event.device != device:
            self._host = wp.empty(rows, dtype=packed.dtype, device="cpu", pinned=True)
            self._host_mask = wp.empty(rows, dtype=int, device="cpu", pinned=True)
            self._event = wp.Event(device)
        wp.copy(self._host, packed, count=rows)
        if mask is not None:
            wp.copy(self._host_mask, mask, count=min(rows, mask.shape[0]))
        device.stream.record_event(self._event)
        self._pending = ("pinned", sim, self._host, None if mask is None else self._host_mask)

    def finish(self) -> np.ndarray:
        """Wait for the copy of `begin`; uint8 [28 M] view of the packed points (M = N, the
        live count, or the masked ones; valid until the next `begin`)."""
        if self._pending is None:
            raise RuntimeError("finish() without begin()")
        kind, sim, buf, mask = self._pending
        self._pending = None
        if kind == "pinned":
            wp.synchronize_event(self._event)
        n = int(sim.particle_count)  # (the copy came after the step: its count has arrived)
        if n == 0:
            return np.empty(0, np.uint8)
        points = buf.numpy()[:n]
        if mask is not None:
            points = points[mask.numpy()[:n] != 0]
        return points.view(np.uint8).reshape(-1)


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
