"""The cores other processes leave this one: the guard of the automatic host-thread count.

A threaded CPU step (`host_threads`) meets at a barrier after every split pass; when another
process keeps one of its cores busy, a descheduled pool thread stalls every barrier, and two
threads on a 2-core machine with one core taken ran the bundled scenes 1.5-3.6x slower (median; 1.46-3.2x mean) than one
thread (benchmarks/cpu/session10). So ``solver.cpu_threads`` = 0 (automatic) uses the cores the
other processes leave free, like OpenMP's dynamic thread count: `HostLoad.free_cores` reads the
busy time of this process's cores (Linux ``/proc/stat``), takes away this process's own CPU time
(all its threads), and rounds what is left (outside a dead band, `BAND`, around the count in
use). A reading covers at least `SAMPLE_S` seconds, and a
new count is taken only after `HOLD_READINGS` readings in a row agree on it, so a burst of
another process does not make the step be captured again and again. Where ``/proc/stat``
cannot be read (not Linux) every core counts as free.
"""

from __future__ import annotations

import os
import time

#: Least seconds a reading covers.
SAMPLE_S = 0.5
#: Readings in a row that must agree before the count changes.
HOLD_READINGS = 2
#: Free cores must differ from the count in use by this much to change it (a dead band around
#: the rounding's half core: on 2 cores another process must take more than 0.75 of one).
BAND = 0.75
#: Columns of a ``/proc/stat`` ``cpuN`` line that are not busy time: idle, iowait.
_IDLE_COLUMNS = (3, 4)
#: Columns summed: user, nice, system, idle, iowait, irq, softirq, steal (guest time is in user).
_COLUMNS = 8


def read_busy_seconds(cpus, path: str = "/proc/stat") -> float | None:
    """Busy seconds so far (all but idle and I/O wait, steal included: time the core was not
    ours to run on) summed over the logical CPUs `cpus` (indices); None when `path` cannot be
    read or lists none of them."""
    try:
        with open(path, "rb") as f:
            text = f.read().decode("ascii", "replace")
    except OSError:
        return None
    wanted = {f"cpu{int(c)}" for c in cpus}
    ticks, seen = 0, 0
    for line in text.splitlines():
        if not line.startswith("cpu") or line.startswith("cpu "):
            continue
        fields = line.split()
        if fields[0] not in wanted:
            continue
        try:
            values = [int(v) for v in fields[1:1 + _COLUMNS]]
        except ValueError:
            return None
        ticks += sum(v for i, v in enumerate(values) if i not in _IDLE_COLUMNS)
        seen += 1
    if seen == 0:
        return None
    return ticks / float(os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100)


def process_cpus() -> list[int]:
    """The logical CPUs this process may run on (its affinity mask; else all of them)."""
    try:
        return sorted(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        return list(range(os.cpu_count() or 1))


def free_cores_of(cores: int, busy_s: float, own_s: float, wall_s: float, current: int | None = None) -> int:
    """Cores of `cores` that other processes left free over `wall_s` seconds in which the cores
    were busy `busy_s` CPU-seconds, `own_s` of them this process's: ``cores - others``
    rounded to the nearest, at least 1; `current` (the count in use) is kept while the free
    cores lie within `BAND` of it, so a load that hovers near a half core does not flip the
    count."""
    if wall_s <= 0.0:
        return max(1, int(cores)) if current is None else int(current)
    free = float(cores) - max(0.0, float(busy_s) - float(own_s)) / float(wall_s)
    if current is not None and abs(free - float(current)) < BAND:
        return int(current)
    return max(1, min(int(cores), int(free + 0.5)))


class HostLoad:
    """The count of free cores, read at most every `SAMPLE_S` seconds (`free_cores`).
    `read_busy`, `own_cpu` and `clock` are the sources (busy seconds of the given CPUs or None,
    this process's CPU seconds, a monotonic clock in seconds) and `cpus` the CPUs read (default:
    the process's mask, read again at every reading: a changed mask starts the count afresh);
    tests pass their own."""

    def __init__(self, *, read_busy=read_busy_seconds, own_cpu=time.process_time, clock=time.monotonic,
                 cpus=None):
        self._read_busy, self._own_cpu, self._clock = read_busy, own_cpu, clock
        self._follow_mask = cpus is None
        self.cpus = list(cpus) if cpus is not None else process_cpus()
        self.count = len(self.cpus)  # (every core free until a reading says otherwise)
        self.readings = 0  # readings taken (each over at least SAMPLE_S seconds)
        self._last = None  # (wall, busy, own) of the last reading
        self._tried = None  # wall time of the last try (a reading or a failed one)
        self._proposed, self._agreeing = self.count, 0

    def free_cores(self) -> int:
        """Cores of this process's mask that other processes leave free (at least 1): the count
        the last `HOLD_READINGS` readings agreed on."""
        now = self._clock()
        if self._tried is not None and now - self._tried < SAMPLE_S:
            return self.count
        self._tried = now
        if self._follow_mask:
            mask = process_cpus()
            if mask != self.cpus:  # (taskset on a running process: start afresh on the new mask)
                self.cpus, self.count, self._last = mask, len(mask), None
                self._proposed, self._agreeing = self.count, 0
        busy = self._read_busy(self.cpus)
        if busy is None:
            return self.count
        own = self._own_cpu()
        last, self._last = self._last, (now, busy, own)
        if last is None:
            return self.count
        self.readings += 1
        got = free_cores_of(len(self.cpus), busy - last[1], own - last[2], now - last[0], self.count)
        if got != self._proposed:
            self._proposed, self._agreeing = got, 0
        self._agreeing += 1
        if self._agreeing >= HOLD_READINGS:
            self.count = self._proposed
        return self.count


_shared: HostLoad | None = None


def shared() -> HostLoad:
    """The process's one reader (every solver of the process asks it)."""
    global _shared
    if _shared is None:
        _shared = HostLoad()
    return _shared
