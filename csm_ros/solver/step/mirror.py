"""StepMirror: what the host learns from a step, without waiting for it.

Every step ends (inside the captured graph) with one thread writing the step's row of a small
ring - its index, the non-finite flag, the fracture counters - that lies in pinned host memory
on CUDA, where the host reads it (`kernels/health.py`, `write_mirror_row`; `mapped`: no copy
node; a device that does not map pinned memory copies the ring after the row instead). The row of step k sits at ``k % rows``, so one captured graph serves every
step, and a row stays readable on the host until step ``k + rows`` overwrites it.

The host never waits for the step it has just submitted. After each launch it records an event
(CUDA); `poll` adopts, in step order and without blocking, the rows of the steps whose events
have completed. `throttle`, before a launch, lets the host run at most `MAX_LEAD` steps ahead of
the last row it has read (it then waits for the oldest: the device still has `MAX_LEAD - 1`
steps queued, so it never idles); that also guarantees no row is overwritten before it is read.
`resolve` waits for every submitted step (what a caller who asks for a count or the events of
the latest step needs). On the CPU the steps run synchronously and every row is there at once.

Counters for the tests and the benchmarks: `waits` (blocking waits for a row, from `resolve`),
`throttle_waits` (waits of `throttle` for a step that had not finished).
"""

from __future__ import annotations

from collections import deque

import numpy as np
import warp as wp

from csm_ros.solver.step.mapped import HostMapped

#: Steps the host may submit ahead of the last step whose row it has read (CUDA).
MAX_LEAD = 3
#: Rows of the ring (more than MAX_LEAD + 1, so a row is read before it is overwritten).
MIRROR_ROWS = MAX_LEAD + 2


class StepMirror:
    """The ring of step rows (host memory the device writes, `mapped`) and the steps in flight.

    Row layout (int32): [0] step index, [1] non-finite flag (sticky: 1 from the first step whose
    state held an inf or NaN), [2 : 2 + counter_slots] the fracture counters (zeros without
    fracture), [-1] step index again.
    """

    #: Tests only: on the CPU, a row becomes visible to `poll` this many steps after its step
    #: was submitted (an emulation of a GPU's asynchrony); `resolve` and `throttle` ignore it.
    visible_lag = 0

    def __init__(self, device, counter_slots: int, precision):
        self.device = wp.get_device(device)
        self.counter_slots = int(counter_slots)
        self.width = self.counter_slots + 3
        self._kernel = precision.kernels("health").write_mirror_row
        # (written by the captured step where the host reads it: pinned host memory on CUDA, `mapped`)
        self._ring = HostMapped((MIRROR_ROWS, self.width), int, self.device)
        self._step_counter = wp.zeros(1, dtype=int, device=self.device)
        self._no_counters = wp.zeros(1, dtype=int, device=self.device)
        self._next_step = None  # index of the next step the device counter will count (host's view)
        # events reused in turn: one is recorded again only after its step was read (throttle)
        self._events = [wp.Event(self.device) for _ in range(MAX_LEAD + 1)] if self.device.is_cuda else None
        self._in_flight: deque = deque()  # (step, event or None), oldest first
        self.last_read = None  # index of the newest step whose row was read
        self.waits = 0
        self.throttle_waits = 0

    # -- inside the step ----------------------------------------------------------------------
    def record(self, nonfinite: wp.array, counters: wp.array | None) -> None:
        """The step's row of the ring, where the host reads it (inside the captured step)."""
        n = self.counter_slots if counters is not None else 0
        wp.launch(self._kernel, dim=1, device=self.device,
                  inputs=[nonfinite, counters if counters is not None else self._no_counters, n],
                  outputs=[self._step_counter, self._ring.device_array])
        self._ring.download()

    @property
    def step_counter(self) -> wp.array:
        """The device counter of the steps (int32 [1]): after `record`, the index of the step
        being recorded (what other rows written later in the step are stamped with)."""
        return self._step_counter

    # -- around the launch (host) -------------------------------------------------------------
    def before_launch(self, step: int) -> None:
        """The next launch makes step ``step + 1``: align the device's step counter with the
        host's (a new state, a restore) - an asynchronous fill, no wait."""
        if self._next_step != step + 1:
            self._step_counter.fill_(int(step))
            self._next_step = step + 1

    def submitted(self, tag=None) -> None:
        """The step counted by `before_launch` was launched (its row and copy enqueued); `tag`
        comes back with its row (the solver's: whether the step recorded fracture counters)."""
        step = self._next_step
        event = None
        if self._events is not None:
            event = self._events[step % len(self._events)]
            self.device.stream.record_event(event)
        self._in_flight.append((step, event, tag))
        self._next_step += 1

    def throttle(self) -> list:
        """Before a launch: adopt what has arrived, then wait while `MAX_LEAD` steps are in flight
        (CUDA; never on the CPU). Returns the rows read (`poll`)."""
        rows = self.poll()
        while len(self._in_flight) >= MAX_LEAD:
            step, event, _ = self._in_flight[0]
            if event is not None and not event.is_complete:
                self.throttle_waits += 1
                wp.synchronize_event(event)
            rows += self._read_through(step)
        return rows

    def poll(self) -> list:
        """Rows [(step, row int32 array, tag)] of the steps completed since the last read, oldest first;
        never blocks."""
        if not self._in_flight:
            return []
        newest = None
        if self.device.is_cuda:
            for step, event, _ in self._in_flight:
                if not event.is_complete:
                    break
                newest = step
        else:
            ready = self._in_flight[-1][0] - int(self.visible_lag)
            if self._in_flight[0][0] <= ready:
                newest = ready
        return self._read_through(newest) if newest is not None else []

    def resolve(self) -> list:
        """Wait for every submitted step and return the rows not read yet (`poll`'s format)."""
        if not self._in_flight:
            return []
        step, event, _ = self._in_flight[-1]
        if event is not None and not event.is_complete:
            self.waits += 1
            wp.synchronize_event(event)
        return self._read_through(step)

    def _read_through(self, newest: int) -> list:
        host = self._ring.view
        out = []
        while self._in_flight and self._in_flight[0][0] <= newest:
            step, _, tag = self._in_flight.popleft()
            row = host[step % MIRROR_ROWS].copy()
            if row[0] != step or row[-1] != step:  # (cannot happen while throttle bounds the lead)
                raise RuntimeError(f"step mirror row {step} was overwritten before the host read it")
            out.append((step, row, tag))
            self.last_read = step
        return out

    @property
    def in_flight(self) -> int:
        """Steps submitted whose rows have not been read."""
        return len(self._in_flight)

    def host_buffers(self) -> tuple:
        """The host arrays the solver reads between steps (pinned memory on CUDA)."""
        return (self._ring.host_array,)

    @staticmethod
    def nonfinite(row: np.ndarray) -> bool:
        return bool(row[1])

    def counters(self, row: np.ndarray) -> np.ndarray:
        return row[2:2 + self.counter_slots]
