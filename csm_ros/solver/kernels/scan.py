"""Exclusive prefix sums of int32 device arrays that can sit inside a captured step.

`Scanner.exclusive_scan` writes ``out[i] = sum(values[:i])`` and the grand total into
``total[slot]``, with no allocation and no host round trip, so it runs inside a CUDA graph's
conditional node (where `wp.utils.array_scan`'s CUB scratch memory cannot be held) and inside
Warp's CPU replay. Integer sums: the same result on every device. Every scan of the solver
goes through it (the fracture stage's and the particle grid's).

CUDA, one launch (`_scan_one_pass`, a single pass with decoupled look-back): each block of
`SCAN_BLOCK` lanes takes the next chunk in the order the blocks start (a ticket, so a block
only ever waits for blocks already running), scans it in shared memory, publishes its chunk
total, then walks back over the earlier chunks' published values until it meets one that
carries its whole prefix (most often the chunk just before), and publishes its own. A status
word packs the value and its kind (``value * 4 + flag``: the two travel in one atomic), so the
sums must stay below 2**29. The last block to finish writes the total and zeroes the status
words and tickets for the next scan, so nothing needs clearing between scans.

CPU: one thread walks the array (`_scan_serial`, the cheapest there), except where the scan is
recorded into a threaded step (`step.host_threads.split_parts` > 1) and may cover at least
`SPLIT_SCAN_MIN` elements: then two passes split over the host threads, one row per chunk of
`SCAN_CHUNK` elements (`_scan_chunk_sums`: each chunk's sum; `_scan_chunks`: each chunk adds the
sums of the chunks before it, in order, and walks its own; the last writes the total). Integer
sums: the same result whatever the thread count, as the serial walk's. `exclusive_scan` with
``method="one_pass"`` runs the CUDA kernel on the CPU too (one lane per block there, so every
element is a chunk; `SCAN_BLOCK` lanes with `warp.config.enable_cpu_blocks`): the tests' check
of its look-back logic.
"""

import warp as wp

from csm_ros.solver.step import host_threads

#: Elements per chunk (one block of this many lanes per chunk on CUDA).
SCAN_BLOCK = 256
#: Elements per chunk of a split CPU scan (one row of `_scan_chunk_sums` / `_scan_chunks`).
SCAN_CHUNK = wp.constant(512)
#: Fewest elements (the scan's count, the bound of its live count) a CPU scan splits from: below
#: it one thread walks it (a split scan costs two launches and their barriers, ~10 us each at
#: 8-16 threads; a serial walk ~3 ns per element).
SPLIT_SCAN_MIN = 4096
#: Status flags of a chunk (low two bits of its status word; the value is the word >> 2).
_AGGREGATE, _INCLUSIVE = 1, 2
#: Largest sum a scan can carry (the status word holds value * 4).
SCAN_MAX_SUM = (1 << 29) - 1


@wp.func
def _live_count(count: int, live: wp.array(dtype=int), live_slots: wp.vec3i):
    """min(count, the sum of ``live`` at the slots of `live_slots` that are >= 0)."""
    n = int(0)
    for k in range(3):
        if live_slots[k] >= 0:
            n += live[live_slots[k]]
    return wp.min(count, n)


@wp.kernel
def _scan_serial(values: wp.array(dtype=int), count: int, live: wp.array(dtype=int), live_slots: wp.vec3i,
                 out: wp.array(dtype=int), total: wp.array(dtype=int), slot: int):
    running = int(0)
    for i in range(_live_count(count, live, live_slots)):
        v = values[i]
        out[i] = running
        running += v
    total[slot] = running


@wp.kernel
def _scan_chunk_sums(values: wp.array(dtype=int), count: int, live: wp.array(dtype=int), live_slots: wp.vec3i,
                     sums: wp.array(dtype=int)):
    """Split scan, first pass: the sum of chunk `chunk` (`SCAN_CHUNK` elements) into ``sums[chunk]``."""
    chunk = wp.tid()
    n = _live_count(count, live, live_slots)
    if chunk >= (n + SCAN_CHUNK - 1) // SCAN_CHUNK:
        return
    s = int(0)
    for i in range(chunk * SCAN_CHUNK, wp.min(n, (chunk + 1) * SCAN_CHUNK)):
        s += values[i]
    sums[chunk] = s


@wp.kernel
def _scan_chunks(values: wp.array(dtype=int), count: int, live: wp.array(dtype=int), live_slots: wp.vec3i,
                 sums: wp.array(dtype=int),
                 # outputs
                 out: wp.array(dtype=int), total: wp.array(dtype=int), slot: int):
    """Split scan, second pass: chunk `chunk` from the sum of the chunks before it (in chunk
    order); the last chunk (chunk 0 of an empty scan) writes the total."""
    chunk = wp.tid()
    n = _live_count(count, live, live_slots)
    if chunk >= wp.max((n + SCAN_CHUNK - 1) // SCAN_CHUNK, 1):
        return
    running = int(0)
    for k in range(chunk):
        running += sums[k]
    for i in range(chunk * SCAN_CHUNK, wp.min(n, (chunk + 1) * SCAN_CHUNK)):
        v = values[i]
        out[i] = running
        running += v
    if (chunk + 1) * SCAN_CHUNK >= n:
        total[slot] = running


@wp.func
def _broadcast(lane: int, value: int):
    """Lane 0's `value` in every lane of the block (the others contribute 0 to a tile sum)."""
    v = int(0)
    if lane == 0:
        v = value
    return wp.tile_sum(wp.tile(v))[0]


@wp.kernel
def _scan_one_pass(values: wp.array(dtype=int), count: int, live: wp.array(dtype=int), live_slots: wp.vec3i, blocks: int,
                   # outputs
                   out: wp.array(dtype=int), total: wp.array(dtype=int), slot: int,
                   # scratch, zero on entry and left zero: [blocks] status words, [2] tickets
                   status: wp.array(dtype=int), tickets: wp.array(dtype=int)):
    _, lane = wp.tid()
    ticket = int(0)
    if lane == 0:
        ticket = wp.atomic_add(tickets, 0, 1)
    chunk = _broadcast(lane, ticket)
    live_count = _live_count(count, live, live_slots)
    i = chunk * wp.block_dim() + lane
    v = int(0)
    if i < live_count:
        v = values[i]
    t = wp.tile(v)
    prefix = wp.untile(wp.tile_scan_exclusive(t))
    aggregate = wp.tile_sum(t)[0]
    offset = int(0)
    if lane == 0:
        if chunk == 0:
            wp.atomic_add(status, 0, aggregate * 4 + _INCLUSIVE)
        else:
            wp.atomic_add(status, chunk, aggregate * 4 + _AGGREGATE)
            j = chunk - 1
            while j >= 0:
                s = wp.atomic_add(status, j, 0)  # (an atomic read: never cached, never torn)
                while s == 0:
                    s = wp.atomic_add(status, j, 0)
                offset += s >> 2
                if (s & 3) == _INCLUSIVE:
                    j = -1
                else:
                    j -= 1
            # AGGREGATE -> INCLUSIVE in one atomic: a reader sees one or the other, whole
            wp.atomic_add(status, chunk, (offset + aggregate) * 4 + _INCLUSIVE - (aggregate * 4 + _AGGREGATE))
    offset = _broadcast(lane, offset)
    if i < live_count:
        out[i] = offset + prefix
    done = int(0)
    if lane == 0:
        done = wp.atomic_add(tickets, 1, 1)
    if _broadcast(lane, done) == blocks - 1:  # every other block has finished its look-back
        if lane == 0:
            total[slot] = wp.atomic_add(status, blocks - 1, 0) >> 2
            tickets[0] = 0
            tickets[1] = 0
        k = lane
        while k < blocks:
            status[k] = 0
            k += wp.block_dim()


class Scanner:
    """Scratch for exclusive scans of arrays up to `capacity` elements on `device`."""

    def __init__(self, capacity: int, device):
        self.capacity = int(capacity)
        self.device = wp.get_device(device)
        # [chunks] status words (on the CPU, where one-pass scans are only for tests, made by the first)
        self._status = None if self.device.is_cpu else wp.zeros(max(1, -(-self.capacity // SCAN_BLOCK)), dtype=int,
                                                                 device=self.device)
        self._tickets = wp.zeros(2, dtype=int, device=self.device)
        self._unbounded = wp.array([SCAN_MAX_SUM], dtype=int, device=self.device)  # (no live count)
        # [chunks] chunk sums of a split CPU scan (allocated here: not inside a capture)
        self._sums = (wp.zeros(max(1, -(-self.capacity // int(SCAN_CHUNK))), dtype=int, device=self.device)
                      if self.device.is_cpu else None)

    def exclusive_scan(self, values: wp.array, out: wp.array, total: wp.array, slot: int, count: int | None = None,
                       *, live: tuple[wp.array, int | tuple[int, ...]] | None = None, method: str | None = None):
        """out[i] = sum(values[:i]) for i < count (default: the whole array, at most `capacity`);
        total[slot] = sum(values[:count]) (below `SCAN_MAX_SUM`). int32 arrays on this scanner's
        device. `live`: (int device array, index or up to 3 indices): the scan covers only the
        first ``min(count, sum of the array at those indices)`` elements, read on the device when
        it runs (a live row count, or a live count plus the rows a pass appended: a captured scan
        follows it; `out` past it is left as it was). `method`: "serial", "split" (CPU: chunks
        over the host threads) or "one_pass" (default: one pass on CUDA; on the CPU split in a
        threaded step from `SPLIT_SCAN_MIN` elements, else serial)."""
        n = int(values.shape[0] if count is None else count)
        if n > self.capacity:
            raise ValueError(f"scan of {n} elements exceeds the scanner capacity {self.capacity}")
        live_array, live_slots = live if live is not None else (self._unbounded, 0)
        live_slots = (int(live_slots),) if isinstance(live_slots, int) else tuple(int(k) for k in live_slots)
        if not 1 <= len(live_slots) <= 3 or min(live_slots) < 0:
            raise ValueError(f"live count slots {live_slots}: one to three indices >= 0")
        slots = wp.vec3i(*(live_slots + (-1,) * (3 - len(live_slots))))
        if method is None and self.device.is_cpu:
            method = "split" if n >= SPLIT_SCAN_MIN and host_threads.split_parts() > 1 else "serial"
        method = method or "one_pass"
        if method == "split":
            chunks = max(1, -(-n // int(SCAN_CHUNK)))
            host_threads.launch(_scan_chunk_sums, dim=chunks, device=self.device,
                                inputs=[values, n, live_array, slots], outputs=[self._sums])
            host_threads.launch(_scan_chunks, dim=chunks, device=self.device,
                                inputs=[values, n, live_array, slots, self._sums], outputs=[out, total, slot])
            return
        if method == "serial":
            wp.launch(_scan_serial, dim=1, device=self.device, inputs=[values, n, live_array, slots],
                      outputs=[out, total, slot])
            return
        if method != "one_pass":
            raise ValueError(f"unknown scan method {method!r}")
        lanes = SCAN_BLOCK if self.device.is_cuda or wp.config.enable_cpu_blocks else 1
        blocks = max(1, -(-n // lanes))
        if self._status is None:
            self._status = wp.zeros(max(1, -(-self.capacity // lanes)), dtype=int, device=self.device)
        wp.launch_tiled(_scan_one_pass, dim=[blocks], block_dim=SCAN_BLOCK, device=self.device,
                        inputs=[values, n, live_array, slots, blocks], outputs=[out, total, slot, self._status, self._tickets])
