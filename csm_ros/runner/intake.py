"""Admission of commands from the command topics: per-topic rate limits, counts, quiet logs.

No ROS here (the node calls it from its subscription callbacks), so a flood can be tested
without a graph:

* every topic has a token bucket (`RateLimit`): ``rate`` commands per second, bursts of up to
  ``burst``; a command past it is refused before it is parsed (the cheap path a flood takes)
  and counted as rejected, reason "rate limit";
* every command the node sees ends in exactly one count: accepted (applied at a step boundary)
  or rejected (rate limit, parse error, refused when applied);
* rejections are logged at most once per topic and `LOG_INTERVAL` seconds, with how many more
  were refused since the last line (one warning per refused command would cost a flood more
  than the commands do).
"""

from __future__ import annotations

import threading
import time
from typing import Callable

#: Shortest interval between two rejection warnings of one topic [s].
LOG_INTERVAL = 1.0


class RateLimit:
    """Token bucket: `rate` tokens per second [1/s], at most `burst` stored (full at start)."""

    def __init__(self, rate: float, burst: int, clock: Callable[[], float] = time.monotonic):
        self._clock = clock
        self.rate, self.burst = float(rate), max(1, int(burst))
        self._tokens = float(self.burst)
        self._last = clock()

    def configure(self, rate: float, burst: int) -> None:
        self.rate, self.burst = float(rate), max(1, int(burst))
        self._tokens = min(self._tokens, float(self.burst))

    def take(self) -> bool:
        """Whether one command may pass now (it takes a token)."""
        now = self._clock()
        self._tokens = min(float(self.burst), self._tokens + (now - self._last) * self.rate)
        self._last = now
        if self._tokens >= 1.0:
            self._tokens -= 1.0
            return True
        return False


class CommandIntake:
    """Counts and rate limits of the command `topics` (thread-safe).

    `log(message)` receives the throttled rejection warnings.
    """

    def __init__(self, topics, rate: float, burst: int, log: Callable[[str], None],
                 clock: Callable[[], float] = time.monotonic):
        self._lock = threading.Lock()
        self._clock = clock
        self._log = log
        self._limits = {t: RateLimit(rate, burst, clock) for t in topics}
        #: per topic: [accepted, rejected, of those rejected by the rate limit, received]
        self._counts = {t: [0, 0, 0, 0] for t in topics}
        self._last_reason = ""
        self._last_log = {t: -float("inf") for t in topics}
        self._unlogged = {t: 0 for t in topics}

    def configure(self, rate: float, burst: int) -> None:
        with self._lock:
            for limit in self._limits.values():
                limit.configure(rate, burst)

    def admit(self, topic: str) -> bool:
        """Whether a command just received on `topic` may be parsed; if not, it is counted as
        rejected by the rate limit."""
        with self._lock:
            self._counts[topic][3] += 1
            if self._limits[topic].take():
                return True
            self._counts[topic][2] += 1
        self.reject(topic, f"rate limit ({self._limits[topic].rate:g} commands/s on '{topic}', "
                           "commands.max_rate)")
        return False

    def accept(self, topic: str) -> None:
        with self._lock:
            self._counts[topic][0] += 1

    def reject(self, topic: str, reason: str) -> None:
        now = self._clock()
        with self._lock:
            self._counts[topic][1] += 1
            self._last_reason = f"{topic}: {reason}"
            if now - self._last_log[topic] < LOG_INTERVAL:
                self._unlogged[topic] += 1
                return
            more, self._unlogged[topic] = self._unlogged[topic], 0
            self._last_log[topic] = now
        self._log(f"rejected a command on '{topic}': {reason}" +
                  (f" ({more} more rejected on '{topic}' since the last report)" if more else ""))

    def counts(self) -> dict:
        """``{"topics": {topic: (accepted, rejected, rate_limited, received)}}``, the total
        ``rejected`` and the ``last_rejection`` reason. received = accepted + rejected + the
        commands still queued for the next step boundary."""
        with self._lock:
            per_topic = {t: tuple(c) for t, c in self._counts.items()}
            return {"topics": per_topic, "rejected": sum(c[1] for c in per_topic.values()),
                    "last_rejection": self._last_reason}
