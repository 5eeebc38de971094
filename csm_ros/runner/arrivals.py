"""`Arrivals`: step reports kept in order until their results have reached the host.

On a GPU the host runs up to `mirror.MAX_LEAD` steps ahead of the device, and a step's fracture
events and counts come home with a later step (`StepReport.arrived`); reading them earlier waits
for the device. The runner (fracture totals) and the node's stream (fracture events, markers,
surface flags) each keep the reports they still have to read here and take them once arrived.
"""

from __future__ import annotations

from collections import deque


class Arrivals:
    """Step reports (`StepReport`) in step order, taken once their results are on the host."""

    def __init__(self):
        self._waiting: deque = deque()

    def add(self, report) -> None:
        """A step was submitted: keep its report until its results arrive."""
        self._waiting.append(report)

    def take(self, *, wait: bool = False) -> list:
        """The reports, oldest first, up to the first whose results have not arrived (with
        `wait`: all of them, their results read even if that waits for the device, e.g. while
        paused, when no later step will bring them)."""
        out = []
        while self._waiting and (wait or self._waiting[0].arrived):
            out.append(self._waiting.popleft())
        return out

    def clear(self) -> None:
        """Forget every report (a reset or scene change: their steps no longer count)."""
        self._waiting.clear()

    def __len__(self) -> int:
        return len(self._waiting)
