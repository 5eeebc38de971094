"""Exclusive prefix sums of int32 device arrays that can sit inside a captured step.

`exclusive_scan` writes ``out[i] = sum(values[:i])`` over the whole array and the grand total
into ``total[slot]``, with no allocation and no host round trip, so it runs inside a CUDA
graph's conditional node (where `wp.utils.array_scan`'s CUB scratch memory cannot be held)
and inside Warp's CPU replay. Integer sums: the same result on every device.

CUDA: one block of `SCAN_BLOCK` lanes per chunk scans its chunk in shared memory
(`wp.tile_scan_exclusive`) and writes the chunk total; one block scans the chunk totals; a
last pass adds each chunk's offset. CPU: one thread walks the array (the cheapest there).
"""

import warp as wp

#: Elements per chunk (one block of this many lanes per chunk on CUDA).
SCAN_BLOCK = 256


@wp.kernel
def _scan_serial(values: wp.array(dtype=int), count: int, out: wp.array(dtype=int), total: wp.array(dtype=int),
                 slot: int):
    running = int(0)
    for i in range(count):
        v = values[i]
        out[i] = running
        running += v
    total[slot] = running


@wp.kernel
def _scan_chunks(values: wp.array(dtype=int), count: int, out: wp.array(dtype=int),
                 chunk_total: wp.array(dtype=int)):
    chunk, lane = wp.tid()
    i = chunk * wp.block_dim() + lane
    v = int(0)
    if i < count:
        v = values[i]
    t = wp.tile(v)
    prefix = wp.untile(wp.tile_scan_exclusive(t))
    s = wp.tile_sum(t)[0]
    if i < count:
        out[i] = prefix
    if lane == 0:
        chunk_total[chunk] = s


@wp.kernel
def _scan_totals(chunk_total: wp.array(dtype=int), chunks: int, chunk_offset: wp.array(dtype=int),
                 total: wp.array(dtype=int), slot: int):
    _, lane = wp.tid()
    carry = int(0)
    base = int(0)
    while base < chunks:
        i = base + lane
        v = int(0)
        if i < chunks:
            v = chunk_total[i]
        t = wp.tile(v)
        prefix = wp.untile(wp.tile_scan_exclusive(t))
        if i < chunks:
            chunk_offset[i] = carry + prefix
        carry += wp.tile_sum(t)[0]
        base += wp.block_dim()
    if lane == 0:
        total[slot] = carry


@wp.kernel
def _scan_add(chunk_offset: wp.array(dtype=int), count: int, out: wp.array(dtype=int)):
    i = wp.tid()
    if i < count:
        out[i] = out[i] + chunk_offset[i // SCAN_BLOCK]


class Scanner:
    """Scratch for exclusive scans of arrays up to `capacity` elements on `device`."""

    def __init__(self, capacity: int, device):
        self.capacity = int(capacity)
        self.device = wp.get_device(device)
        chunks = max(1, (self.capacity + SCAN_BLOCK - 1) // SCAN_BLOCK)
        self._chunk_total = wp.zeros(chunks, dtype=int, device=self.device)
        self._chunk_offset = wp.zeros(chunks, dtype=int, device=self.device)

    def exclusive_scan(self, values: wp.array, out: wp.array, total: wp.array, slot: int, count: int | None = None):
        """out[i] = sum(values[:i]) for i < count (default: the whole array, at most `capacity`);
        total[slot] = sum(values[:count]). int32 arrays on this scanner's device."""
        n = int(values.shape[0] if count is None else count)
        if n > self.capacity:
            raise ValueError(f"scan of {n} elements exceeds the scanner capacity {self.capacity}")
        if self.device.is_cpu:
            wp.launch(_scan_serial, dim=1, device=self.device, inputs=[values, n], outputs=[out, total, slot])
            return
        chunks = max(1, (n + SCAN_BLOCK - 1) // SCAN_BLOCK)
        wp.launch_tiled(_scan_chunks, dim=[chunks], block_dim=SCAN_BLOCK, device=self.device,
                        inputs=[values, n], outputs=[out, self._chunk_total])
        wp.launch_tiled(_scan_totals, dim=[1], block_dim=SCAN_BLOCK, device=self.device,
                        inputs=[self._chunk_total, chunks], outputs=[self._chunk_offset, total, slot])
        wp.launch(_scan_add, dim=n, device=self.device, inputs=[self._chunk_offset, n], outputs=[out])
