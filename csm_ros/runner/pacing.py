"""Real-time pacing of the simulation loop and the achieved real-time factor.

`Pacer` keeps simulated time in step with the wall clock at a target real-time factor
(simulated seconds per wall second). When the solver falls behind by more than `max_lag`
wall seconds it re-anchors instead of catching up, so a slow solver never builds a backlog:
it simply runs as fast as it can and the diagnostics report the lower achieved factor.
`SimTimeGate` paces publications at a rate in simulated time.
"""

from __future__ import annotations

import threading
import time


class Pacer:
    """Decides how long to sleep after each step.

    Attributes:
        max_lag: how far behind schedule [s, wall] the loop may fall before it re-anchors.
        behind_count: how many times it fell behind and dropped the backlog.
    """

    def __init__(self, max_lag: float = 0.25, clock=time.monotonic):
        self.max_lag = float(max_lag)
        self.clock = clock
        self.behind_count = 0
        self._anchor_wall: float | None = None
        self._anchor_sim = 0.0
        self._factor = None

    def restart(self) -> None:
        """Forget the schedule (after a pause, reset, reload or a factor change)."""
        self._anchor_wall = None

    def delay(self, sim_time: float, factor: float) -> float:
        """Seconds to sleep now so that `sim_time` is reached on schedule (0 if late or unpaced)."""
        now = self.clock()
        if factor <= 0.0:
            self._anchor_wall = None
            return 0.0
        if self._anchor_wall is None or factor != self._factor:
            self._anchor_wall, self._anchor_sim, self._factor = now, sim_time, factor
            return 0.0
        target = self._anchor_wall + (sim_time - self._anchor_sim) / factor
        wait = target - now
        if wait < -self.max_lag:
            self.behind_count += 1
            self._anchor_wall, self._anchor_sim = now, sim_time
            return 0.0
        return max(0.0, wait)


class RateMeter:
    """Achieved real-time factor and step statistics over a window (one diagnostics period).

    Thread-safe: the simulation thread adds, the diagnostics timer takes.
    """

    def __init__(self, clock=time.monotonic):
        self.clock = clock
        self._lock = threading.Lock()
        self._clear(clock())

    def _clear(self, now: float) -> None:
        self._start = now
        self._sim = 0.0
        self._steps = 0
        self._step_ms_sum = 0.0
        self._step_ms_max = 0.0
        self._publish_ms_sum = 0.0
        self._publishes = 0
        self._fractures = 0

    def add_step(self, sim_dt: float, step_ms: float, fractures: int = 0) -> None:
        with self._lock:
            self._sim += sim_dt
            self._steps += 1
            self._step_ms_sum += step_ms
            self._step_ms_max = max(self._step_ms_max, step_ms)
            self._fractures += fractures

    def add_publish(self, ms: float) -> None:
        with self._lock:
            self._publish_ms_sum += ms
            self._publishes += 1

    def take(self) -> dict:
        """Statistics since the last `take`: achieved factor, step rate and timings."""
        with self._lock:
            now = self.clock()
            wall = max(now - self._start, 1e-9)
            out = {
                "window_s": wall,
                "realtime_factor": self._sim / wall,
                "steps": self._steps,
                "steps_per_second": self._steps / wall,
                "step_ms_mean": self._step_ms_sum / self._steps if self._steps else 0.0,
                "step_ms_max": self._step_ms_max,
                "publish_ms_mean": self._publish_ms_sum / self._publishes if self._publishes else 0.0,
                "fractures": self._fractures,
            }
            self._clear(now)
        return out


class SimTimeGate:
    """Lets publications through at `rate` per second of simulated time (``output.points_rate``,
    ``camera.rate``): on a fixed schedule 1/rate s apart from the first one, so the mean rate is
    `rate` even when it is not a divisor of the step rate (with dt = 1/60 s and 25 Hz, every 2nd
    or 3rd step); at most one per step (a rate above the step rate gives every step). Simulated
    time going back (a reset, a reload) starts the schedule again."""

    def __init__(self):
        self._next: float | None = None
        self._prev = -float("inf")

    def due(self, sim_time: float, rate: float) -> bool:
        """Whether a publication at `sim_time` [s] is due at `rate` [Hz] (> 0); records it if so."""
        t, period = float(sim_time), 1.0 / float(rate)
        restart = self._next is None or t < self._prev
        self._prev = t
        if restart:
            self._next = t + period
            return True
        if t < self._next - 1e-9 * max(1.0, abs(t)):
            return False
        self._next += period
        if self._next <= t:  # fell behind the schedule (a rate above the step rate, a pause)
            self._next = t + period
        return True

    def restart(self) -> None:
        self._next, self._prev = None, -float("inf")
