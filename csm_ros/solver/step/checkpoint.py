"""Checkpoints: what a recovery from a non-finite or runaway state goes back to (`Simulation`).

A checkpoint is a second `State` on the simulation's device, with the same capacities, that the
live state - particles, clusters and the whole device topology with its live counts (`active`) -
is copied into by device-to-device copies queued behind the step (`State.copy_pairs`: some forty
arrays; on a GPU one replay of a graph of them, captured again when an array was reallocated:
one by one, their copies made each checkpoint step of the H200 host 0.5-1.2 ms slower), plus a
copy of the fracture stage's counters (next fragment id, pieces) and the host values of that
step boundary (time, step, parameters). Taking one reads nothing from the device and waits for
nothing, so the free-running loop stays host-free (`mirror.py`); only a recovery reads it back
(`Checkpoint.snapshot`, a host copy that `Simulation.restore` continues from).

Two slots: the *confirmed* checkpoint, of a step the host knows ended finite, and a *pending*
one, taken after a step whose mirror row has not arrived yet (on a GPU up to `mirror.MAX_LEAD`
steps later). The pending one becomes the confirmed one once that row shows a finite state; if
the row shows the failure, the pending copy is of a discarded state and is never used (on the
CPU the row is there at once, so a checkpoint is confirmed as soon as it is taken). A new
checkpoint is taken every ``solver.checkpoint_interval`` seconds of simulated time (once the
previous one is confirmed), so a recovery goes back at most about the interval plus
`mirror.MAX_LEAD` steps; also before every parameter change (the host has then waited for the
steps in flight, so it is confirmed at once) and before the first step.

Buffer growth and topology changes (fracture) keep a checkpoint valid: it holds its own copy of
the topology and of the capacities it was taken at; a slot is reallocated when the live state's
device, precision or capacities differ from its own, and a recovery re-uploads the checkpoint's
topology into the live buffers (which are at least as large).
"""

from __future__ import annotations

from dataclasses import dataclass

import warp as wp

from csm_ros.solver.data.model import copy_prefix
from csm_ros.solver.data.state import State
from csm_ros.solver.kernels import topology_change as ftk
from csm_ros.solver.step import host_threads


@dataclass
class Snapshot:
    """Host copy of everything a simulation needs to continue from one step boundary.

    Attributes:
        host: live rows of the state arrays (`State.to_host`).
        topology: the host `Topology` those rows belong to.
        time: simulated time [s]; step: steps taken; next_fragment_id: next unused fragment id.
        fragments: separate pieces; params: the parameters in force.
        toughness_key: `State.toughness_key` (the grips the toughness multipliers belong to).
    """

    host: dict
    topology: object
    time: float
    step: int
    next_fragment_id: int
    fragments: int
    params: object
    toughness_key: tuple | None = None


class Checkpoint:
    """One slot: a device copy of a state at a step boundary.

    Attributes:
        state: the device copy (`State` of the slot's device, precision and capacities; its host
            live counts are set only when it is read back).
        counters: int [ftk.COUNTER_SLOTS] copy of the fracture stage's counters, or None when
            the simulation had no fracture stage (then `next_fragment_id` and `fragments` hold
            the host values).
        time: simulated time [s]; step: steps taken; params: the parameters in force;
        toughness_key: `State.toughness_key`; next_fragment_id, fragments: see `counters`.
    """

    def __init__(self, model):
        self.state = State(model)
        self.capacities = tuple(model.capacities)
        self.counters = None
        self.has_counters = False
        self.time, self.step, self.params = 0.0, 0, None
        self.toughness_key, self.next_fragment_id, self.fragments = None, 1, 1
        # (CUDA) the captured copies of `take` and the arrays they were captured for
        self._graph, self._graph_key = None, None

    def fits(self, model) -> bool:
        """Whether this slot can take a copy of a state of `model` (device, precision, capacities)."""
        return (self.state.device == model.device and self.state.precision.name == model.precision.name
                and self.capacities == tuple(model.capacities))

    def _pairs(self, state, solver) -> list:
        """(this slot's array, the live one) for every copy of a checkpoint of `state`."""
        pairs = self.state.copy_pairs(state)
        if solver.fracture is not None:
            if self.counters is None:
                self.counters = wp.zeros(ftk.COUNTER_SLOTS, dtype=int, device=state.device)
            pairs.append((self.counters, solver.fracture.counters))
        return pairs

    def prepare(self, state, solver):
        """On a GPU, the graph of this slot's copies of `state` (captured here when an array
        changed since the last capture, so a later `take` only replays it); None on the CPU."""
        device = wp.get_device(state.device)
        if not device.is_cuda:
            return None
        pairs = self._pairs(state, solver)
        key = tuple((d.ptr, s.ptr, min(d.shape[0], s.shape[0])) for d, s in pairs)
        if key != self._graph_key:
            self._graph = host_threads.capture(device, 1, lambda: [copy_prefix(d, s) for d, s in pairs])
            self._graph_key = key
        return self._graph

    def take(self, state, solver, params) -> None:
        """Copy `state` (and `solver`'s fracture counters) into this slot: device copies only
        (on a GPU the replay of a graph of them, `prepare`)."""
        fracture = solver.fracture
        self.has_counters = fracture is not None
        if fracture is None:
            self.next_fragment_id, self.fragments = int(state.next_fragment_id), int(solver.fragment_count)
        graph = self.prepare(state, solver)
        if graph is not None:
            host_threads.capture_launch(graph)
        else:
            for d, s in self._pairs(state, solver):
                copy_prefix(d, s)
        self.time, self.step, self.params, self.toughness_key = state.time, state.step, params, state.toughness_key

    def snapshot(self) -> Snapshot:
        """The host copy of this checkpoint (reads the device: a recovery's work, never a step's)."""
        s = self.state
        s.topology.adopt_device_counts()
        next_id, pieces = self.next_fragment_id, self.fragments
        if self.has_counters:
            c = self.counters.numpy()
            next_id, pieces = int(c[ftk.NEXT_FRAGMENT]), int(c[ftk.PIECES])
        return Snapshot(s.to_host(), s.topology.host(), self.time, self.step, next_id, pieces, self.params,
                        self.toughness_key)


class Checkpoints:
    """The confirmed and the pending checkpoint of a simulation (module docstring).

    Attributes:
        taken: checkpoints taken so far (for the tests and the benchmarks).
    """

    def __init__(self):
        self._slots: list[Checkpoint | None] = [None, None]
        self._confirmed: int | None = None  # slot index of the confirmed checkpoint
        self._pending: int | None = None  # slot index of a checkpoint whose step's row is awaited
        self.taken = 0

    def clear(self) -> None:
        """Forget every checkpoint (a reset: the next step takes a new one first)."""
        self._confirmed = self._pending = None

    @property
    def confirmed(self) -> Checkpoint | None:
        """The newest checkpoint of a state known to be finite (None before the first)."""
        return self._slots[self._confirmed] if self._confirmed is not None else None

    @property
    def latest_time(self) -> float | None:
        """Simulated time [s] of the newest checkpoint, pending or confirmed (None: none)."""
        index = self._pending if self._pending is not None else self._confirmed
        return self._slots[index].time if index is not None else None

    def take(self, sim, *, confirmed: bool) -> None:
        """Copy `sim`'s state into the slot that is not the confirmed one; `confirmed`: the caller
        knows the state is finite (it waited for every step), else it is pending until
        `update` sees its step's row. Nothing is taken when the confirmed checkpoint is already of
        this step (so the parameters of the first of several changes at one step are kept)."""
        current = self.confirmed
        if current is not None and current.step == sim.state.step and current.time == sim.state.time:
            self._pending = None
            return
        index = 1 if self._confirmed == 0 else 0
        slot = self._slot(index, sim)
        slot.take(sim.state, sim.solver, sim.params)
        # the other slot's graph too, before a step needs it (a capture costs ~1.6 ms on a GPU
        # host); made here when there is none, never reallocated here: it may hold the confirmed
        # checkpoint, of smaller buffers since a growth
        other = self._slots[1 - index]
        if other is None:
            other = self._slot(1 - index, sim)
        if other.fits(sim.model):
            other.prepare(sim.state, sim.solver)
        self.taken += 1
        if confirmed:
            self._confirmed, self._pending = index, None
        else:
            self._pending = index

    def _slot(self, index: int, sim) -> Checkpoint:
        """Slot `index`, (re)allocated where it does not fit `sim`'s model."""
        slot = self._slots[index]
        if slot is None or not slot.fits(sim.model):
            slot = self._slots[index] = Checkpoint(sim.model)
            slot.capacities = tuple(sim.model.capacities)
        return slot

    def update(self, sim, interval: float) -> None:
        """After a step that did not fail (host values only, no device read): confirm the pending
        checkpoint once its step's row has arrived finite, and take a new pending one when the
        newest is `interval` seconds of simulated time old or older and none is pending (on the
        CPU, where the step's row is already there, it is confirmed at once)."""
        last_read = sim.solver.mirror.last_read
        self.settle(last_read)
        if self._pending is not None:
            return
        latest = self.latest_time
        if latest is None or sim.state.time - latest >= interval - 0.5 * float(sim.params.solver_dt):
            self.take(sim, confirmed=False)
            self.settle(last_read)

    def settle(self, last_read: int | None, first_bad: int | None = None) -> None:
        """Decide the pending checkpoint from the rows read so far: `last_read`, the newest step
        whose row was read; `first_bad`, the first step whose row showed a failure (None: none).
        A checkpoint of a step before the failure is confirmed (its row was read, and was
        finite), one of the failing step or later is discarded, one whose row has not arrived
        stays pending."""
        if self._pending is None:
            return
        step = self._slots[self._pending].step
        if first_bad is not None and step >= first_bad:
            self._pending = None
        elif first_bad is not None or (last_read is not None and last_read >= step):
            self._confirmed, self._pending = self._pending, None

    def confirm_all(self) -> None:
        """Every submitted step is known to be finite (the host waited for them): confirm the
        pending checkpoint."""
        if self._pending is not None:
            self._confirmed, self._pending = self._pending, None

    def __len__(self) -> int:
        return int(self._confirmed is not None) + int(self._pending is not None)

