"""`Snapshot`: what the simulation thread knows after a step, frozen for other threads.

The runner builds one after every step, reset, reload and service on its own thread and swaps
it in with a single reference assignment; the ROS adapters on the executor thread (the
diagnostics timer, parameter checks) read only snapshots, never the `Simulation` itself.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Snapshot:
    """The simulation's state at one step boundary (SI units).

    Attributes:
        scene: name of the scene running.
        device: the Warp device it runs on ("cpu", "cuda:0").
        status: "running", "loading scene 'x'", "failed: ..." (the runner's own state).
        paused: whether stepping is paused (the ~/pause service).
        time: simulated time [s]; step: steps since the start or the last reset.
        params: the `SimParams` in effect (frozen).
        particles, clusters, fragments: live counts after the step.
        particle_capacity, cluster_capacity: buffer capacities (growth ahead of need).
        fractures_total: fracture events since the start, the last reset or scene change, of the
            steps whose results have reached the host (on a GPU up to `mirror.MAX_LEAD` steps late);
            fragments likewise.
        interactions, projectiles, projectiles_expired: the command inbox's interaction counts.
        graph_captures: CUDA graph captures so far (0 on the CPU).
        cpu_threads: host threads the next CPU step runs on (``solver.cpu_threads`` as the scene's
            size and, when automatic, the other processes' load leave it; 1 on CUDA).
        recoveries: non-finite or runaway states recovered from.
        planes_dropped: split half-spaces a full self-collision proxy could not take
            (`Simulation.planes_dropped`; profile reference_2016).
        last_recovery: (monotonic wall time [s], description) of the latest recovery, or None.
        last_recovery_back: how far back the latest recovery went: (simulated seconds [s],
            steps); (0.0, 0) before the first. The simulated time, /clock and the stamps
            continue from the restored time (docs/NODE.md "Non-finite states").
        fell_behind: how often pacing gave up catching up with the wall clock.
    """

    scene: str
    device: str
    status: str
    paused: bool
    time: float
    step: int
    params: Any
    particles: int
    clusters: int
    fragments: int
    particle_capacity: int
    cluster_capacity: int
    fractures_total: int
    interactions: int
    projectiles: int
    projectiles_expired: int
    graph_captures: int
    recoveries: int
    planes_dropped: int
    last_recovery: tuple[float, str] | None
    fell_behind: int
    last_recovery_back: tuple[float, int] = (0.0, 0)
    cpu_threads: int = 1
