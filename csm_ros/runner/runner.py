"""`Runner`: the simulation thread of `csm_node`, without ROS.

It owns the `Simulation` and one thread that steps it, paces it against the wall clock and hands
each step to the node's outputs. Other threads meet it only through a lock-protected inbox read
at step boundaries, so a running step is never disturbed:

* `change` (validated parameter values) and `change_scene` (a scene to load);
* `queue` (commands with an ``apply(control, time)``; counted accepted or rejected in `intake`);
* `submit` (reset, pause, resume, step requests; the caller waits on the returned request).

After every step, reset, reload and service it publishes a frozen `Snapshot` (the `snapshot`
attribute, swapped in whole); the executor thread reads only snapshots, never the simulation.
What leaves the process goes through `Outputs`, called on the simulation thread.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

from csm_ros.runner import heap
from csm_ros.runner.arrivals import Arrivals
from csm_ros.runner.intake import CommandIntake
from csm_ros.runner.pacing import Pacer, RateMeter
from csm_ros.runner.snapshot import Snapshot
from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.commands.control import CommandError
from csm_ros.solver.commands.interactions import Projectile, interaction_from_spec
from csm_ros.solver.data.model import resolve_device
from csm_ros.spec.colliders import colliders_from_text
from csm_ros.spec.params import PARAM_SPECS, ParamError, apply_overrides

#: Topics of the commands, counted apart in `intake`.
COMMAND_TOPICS = ("impulse", "projectile", "plane", "interaction")
#: How long a request waits for the simulation thread to act [s] (a scene reload may be slow).
REQUEST_TIMEOUT = 120.0
#: While paused, the current state goes out again this often [s, wall] (late subscribers).
PAUSED_REPUBLISH_S = 1.0


class Outputs(Protocol):
    """What the runner calls on its thread (the node's publishers implement it)."""

    def restarted(self, sim: Simulation) -> None:
        """A new run began (start, reset, scene reload): drop the old run's markers, publish the
        initial state."""

    def before_step(self, sim: Simulation, t_end: float) -> None:
        """The next step is about to run and will end at simulated time `t_end` [s]."""

    def after_step(self, sim: Simulation, report) -> None:
        """A step ran (`report`: its `StepReport`)."""

    def paused(self, sim: Simulation) -> None:
        """About every `PAUSED_REPUBLISH_S` while paused: the current state once more."""

    def params_changed(self, sim: Simulation, changes: dict[str, Any]) -> None:
        """Parameter changes were adopted (dotted name -> new value)."""

    def mirror(self, values: dict[str, Any]) -> None:
        """The simulation changed these parameters itself (a new scene's settings, a refused
        change reverted): mirror them into the node's parameters."""

    def failed(self, message: str) -> None:
        """The simulation thread stopped on an unexpected error."""


class Logger(Protocol):
    def info(self, message: str) -> None: ...
    def warning(self, message: str) -> None: ...
    def error(self, message: str) -> None: ...


@dataclass
class Request:
    """A service request handed to the simulation thread; `done` is set with the outcome."""

    kind: str
    done: threading.Event = field(default_factory=threading.Event)
    success: bool = False
    message: str = ""


def check_device(name: str) -> str:
    """The Warp device `name` resolves to (`ParamError` if there is none)."""
    try:
        return resolve_device(name)
    except (ValueError, RuntimeError) as e:
        raise ParamError(f"solver.device: {e}") from None


def build_simulation(scene, params) -> Simulation:
    """A `Simulation` of `scene` (a `SceneSpec`) with `params`, plus the colliders of the
    ``colliders`` parameter among its interactions."""
    sim = Simulation(scene, params)
    for spec in colliders_from_text(str(sim.params.colliders)):
        sim.control.add(spec["name"], interaction_from_spec(spec, birth=sim.time))
    return sim


class Runner:
    """Steps one `Simulation` on its own thread (see the module docstring).

    Args:
        sim: the simulation to run (its scene is `scene_name`).
        scene_name: the name it was loaded by (what the ``scene`` parameter reads).
        outputs: receives every step (`Outputs`), on the simulation thread.
        logger: info / warning / error lines (the node's logger).
        load_scene: name -> `SceneSpec` (for scene changes not loaded by the caller).
        explicit: parameters the user set: a scene change keeps their values.
    """

    def __init__(self, sim: Simulation, scene_name: str, *, outputs: Outputs, logger: Logger,
                 load_scene: Callable[[str], Any], explicit: set[str] = frozenset()):
        self.sim = sim
        self.outputs, self.log, self._load_scene = outputs, logger, load_scene
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._inbox_params: dict[str, Any] = {}
        self._inbox_scene = None
        self._commands: deque = deque()
        self._requests: deque = deque()
        self._paused = False
        self._captures = 0
        self._fractures_total = 0
        self._fragments = 1
        self._arriving = Arrivals()  # reports of steps whose results are not on the host yet
        self._recoveries = 0
        self._last_recovery: tuple[float, str] | None = None
        self._last_recovery_back = (0.0, 0)  # (simulated seconds [s], steps) the latest recovery went back
        self._status = "running"
        self._scene_name = scene_name
        # the scene it runs once the queued reload (if any) is done, and whether one is loading now
        self._scene_wanted, self._scene_loading = scene_name, False
        self._explicit = set(explicit)
        self._last_paused_publish = -float("inf")
        self._due = 0.0  # monotonic time [s] at which the next step is due
        self.meter = RateMeter()
        self.pacer = Pacer()
        p = sim.params
        self.intake = CommandIntake(COMMAND_TOPICS, p.commands_max_rate, p.commands_queue_depth, logger.warning)
        self.failed = False
        self.snapshot = self._snapshot()
        self._thread = threading.Thread(target=self._run, name="csm_sim", daemon=True)

    # -- any thread ---------------------------------------------------------------------------------
    def start(self) -> None:
        self._thread.start()

    @property
    def paused(self) -> bool:
        with self._lock:
            return self._paused

    def change(self, changes: dict[str, Any]) -> None:
        """Adopt validated parameter values (dotted name -> value) at the next step boundary; a
        value equal to the one in effect (or already queued) is no change."""
        current = self.snapshot.params
        with self._lock:
            for name, value in changes.items():
                if not same_value(name, value, self._inbox_params.get(name, current.get(name))):
                    self._inbox_params[name] = value
                    self._explicit.add(name)
        self._wake.set()

    def change_scene(self, name: str, spec=None) -> None:
        """Load scene `name` (its `SceneSpec` `spec` if the caller loaded it already) at the next
        step boundary; setting the running scene back before then cancels the reload."""
        with self._lock:
            if name == self._scene_wanted:
                return  # the scene it runs, or is about to run, already: nothing to reload
            self._scene_wanted = name
            if name == self._scene_name and not self._scene_loading:
                self._inbox_scene = None  # set back before the boundary: no change
                return
            # (while a reload runs, setting the old scene back queues it again)
            self._inbox_scene = (name, spec if spec is not None else self._load_scene(name))
        self._wake.set()

    def queue(self, command) -> None:
        """Apply `command` (``command.apply(control, time)``, ``command.topic``) at the next step."""
        with self._lock:
            self._commands.append(command)
        self._wake.set()

    def submit(self, kind: str, timeout: float = REQUEST_TIMEOUT) -> Request:
        """Hand a "reset", "pause", "resume" or "step" request to the simulation thread and wait
        until it acted (or `timeout` [s] passed)."""
        req = Request(kind)
        with self._lock:
            self._requests.append(req)
        self._wake.set()
        if not req.done.wait(timeout):
            req.success, req.message = False, f"{kind}: timed out waiting for the simulation thread"
        return req

    def stop(self, timeout: float = 10.0) -> None:
        """Stop the simulation thread (waits for the running step) and answer pending requests."""
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        with self._lock:
            pending = list(self._requests)
            self._requests.clear()
        for req in pending:
            req.success, req.message = False, "node is shutting down"
            req.done.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    # -- the simulation thread ----------------------------------------------------------------------
    def _snapshot(self) -> Snapshot:
        sim = self.sim
        interactions = sim.control.snapshot()[0].values()
        model = sim.model
        with self._lock:
            paused = self._paused
        return Snapshot(
            scene=sim.scene.name, device=str(sim.device), status=self._status, paused=paused, time=sim.time,
            step=sim.step_count, params=sim.params, particles=sim.particle_count, clusters=sim.cluster_count,
            fragments=self._fragments, particle_capacity=int(getattr(model, "particle_capacity", 1)),
            cluster_capacity=int(getattr(model, "cluster_capacity", 1)), fractures_total=self._fractures_total,
            interactions=len(interactions), projectiles=sum(isinstance(i, Projectile) for i in interactions),
            projectiles_expired=sim.control.expired_projectiles, graph_captures=self._captures,
            recoveries=self._recoveries, planes_dropped=sim.planes_dropped, last_recovery=self._last_recovery,
            fell_behind=self.pacer.behind_count,
            last_recovery_back=self._last_recovery_back, cpu_threads=sim.solver.cpu_threads_for())

    def _publish_snapshot(self) -> None:
        self.snapshot = self._snapshot()

    def _run(self) -> None:
        try:
            heap.settle()  # (the scene's objects out of later full collections, before the first frame)
            self.outputs.restarted(self.sim)
            was_paused = False
            while not self._stop.is_set():
                # (a scene set during a reload loads before any request is served)
                while self._apply_inbox() and not self._stop.is_set():
                    pass
                with self._lock:
                    requests = list(self._requests)
                    self._requests.clear()
                for req in requests:
                    self._serve(req)
                with self._lock:
                    paused = self._paused
                if paused:
                    was_paused = True
                    now = time.monotonic()
                    if now - self._last_paused_publish >= PAUSED_REPUBLISH_S:
                        self._last_paused_publish = now
                        self.outputs.paused(self.sim)
                    self._wake.wait(0.05)
                    self._wake.clear()
                    continue
                if was_paused:
                    self._restart_pacing()
                    was_paused = False
                now = time.monotonic()
                if now < self._due:  # early: the next step's buffer growth or graph capture now, off the step
                    done = self.sim.prepare_step()
                    if "capture" in done:
                        self._captures += 1
                        heap.settle(full=False)  # (the capture's objects out of later full collections)
                    if done:
                        continue
                if now < self._due:  # early: sleep, but wake for commands, parameters, services
                    self._wake.wait(self._due - now)
                    self._wake.clear()
                    continue
                self._step_once()
                wait = self.pacer.delay(self.sim.time, float(self.sim.params.solver_realtime_factor))
                self._due = time.monotonic() + wait
        except Exception as e:  # noqa: BLE001 - report, then stop
            if not self._stop.is_set():
                self._status = f"failed: {e}"
                self.failed = True
                self._publish_snapshot()
                self.outputs.failed(f"simulation thread failed: {type(e).__name__}: {e}")

    def _apply_inbox(self) -> bool:
        """At a step boundary: adopt parameter changes, or a scene reload (then True: another
        reload may have been queued while this one ran, and the caller applies the inbox again
        before it serves a request, so a request always acts on the scene set before it)."""
        with self._lock:
            changes, self._inbox_params = self._inbox_params, {}
            scene, self._inbox_scene = self._inbox_scene, None
            self._scene_loading = scene is not None
        sim = self.sim
        if scene is not None:
            try:
                self._reload_scene(scene, changes)
            finally:
                with self._lock:
                    self._scene_loading = False
            return True
        # a value set and set back before this boundary is no change (no migration, no recapture)
        changes = {k: v for k, v in changes.items() if not same_value(k, v, sim.params.get(k))}
        if not changes:
            return False
        new = apply_overrides(sim.params, changes)
        if "solver.device" in changes:
            old_device = sim.device
            sim.to_device(check_device(new.solver_device))
            self.log.info(f"migrated the simulation from {old_device} to {sim.device}")
        sim.set_params(new)
        if "commands.max_rate" in changes:
            self.intake.configure(new.commands_max_rate, new.commands_queue_depth)
        if "solver.realtime_factor" in changes:
            self._restart_pacing()
        self._publish_snapshot()
        self.outputs.params_changed(sim, changes)
        return False

    def _reload_scene(self, scene, changes: dict) -> None:
        """Replace the simulation: defaults < the new scene's values < what the user set."""
        name, spec = scene
        old = self.sim
        self._status = f"loading scene '{name}'"
        self._publish_snapshot()
        try:
            with self._lock:
                kept = {k: old.params.get(k) for k in self._explicit}
            params = scene_params(spec, overrides={**kept, **changes})
            sim = build_simulation(spec, params)
        except Exception as e:  # noqa: BLE001 - keep running the old scene
            self.log.error(f"could not load scene '{name}': {e}; keeping '{self._scene_name}'")
            with self._lock:
                self._inbox_params = {**changes, **self._inbox_params}
                if self._inbox_scene is None:  # (nothing newer queued meanwhile)
                    self._scene_wanted = self._scene_name
            self._status = "running"
            self._publish_snapshot()
            self.outputs.mirror({"scene": self._scene_name})
            return
        self.sim = sim
        heap.settle()  # (a scene load: the old scene's garbage freed, the new one's objects frozen)
        self._scene_name = name
        self._status = "running"
        self._after_restart()
        self.outputs.mirror({s.name: params.get(s.name) for s in PARAM_SPECS if s.name != "scene"
                             and s.name not in changes and params.get(s.name) != old.params.get(s.name)})
        self.outputs.params_changed(sim, {k: v for k, v in sim.params.to_dict().items() if v != old.params.get(k)})
        self.log.info(f"loaded scene '{spec.name}': {sim.particle_count} particles, "
                      f"{sim.cluster_count} clusters on {sim.device}")

    def _serve(self, req: Request) -> None:
        try:
            if req.kind == "reset":
                self.sim.reset()
                self._after_restart()
                req.success, req.message = True, f"reset scene '{self.sim.scene.name}' to t=0"
            elif req.kind in ("pause", "resume"):
                with self._lock:
                    self._paused = req.kind == "pause"
                self._publish_snapshot()
                req.success = True
                req.message = ("paused" if req.kind == "pause" else "running") + f" at t={self.sim.time:.6f} s"
            elif req.kind == "step":
                report = self._step_once()
                req.success, req.message = True, f"step {report.step}, t={report.time:.6f} s"
            else:
                req.success, req.message = False, f"unknown request '{req.kind}'"
        except Exception as e:  # noqa: BLE001 - the service reports it
            req.success, req.message = False, f"{req.kind} failed: {type(e).__name__}: {e}"
        finally:
            req.done.set()

    def _restart_pacing(self) -> None:
        self.pacer.restart()
        self._due = 0.0

    def _after_restart(self) -> None:
        """After a reset or a scene reload: the counts of the old run end with it."""
        self._fractures_total, self._fragments = 0, 1
        self._arriving.clear()
        self._restart_pacing()
        self._publish_snapshot()
        self.outputs.restarted(self.sim)

    def _apply_commands(self) -> None:
        with self._lock:
            queued = list(self._commands)
            self._commands.clear()
        for c in queued:
            try:
                c.apply(self.sim.control, self.sim.time)
            except CommandError as e:
                self.intake.reject(c.topic, str(e))
            else:
                self.intake.accept(c.topic)

    def _step_once(self):
        self._apply_commands()
        sim = self.sim
        t_before = sim.time
        self.outputs.before_step(sim, t_before + float(sim.params.solver_dt))
        report = sim.step()
        if report.recovery is not None:
            self._recovered(report.recovery)
        self._captures += report.launch == "capture"
        self._arriving.add(report)
        self.meter.add_step(sim.time - t_before, report.wall_ms, self._count_arrived())
        self._publish_snapshot()
        self.outputs.after_step(sim, report)
        return report

    def _count_arrived(self) -> int:
        """Fold the fracture counts of the steps whose results have reached the host (on a GPU
        up to `mirror.MAX_LEAD` steps late; reading one earlier would wait for its step) into
        the totals; returns how many fractures they had."""
        n = 0
        for report in self._arriving.take():
            n += len(report.fractures)
            self._fragments = report.fragment_count
        self._fractures_total += n
        return n

    def _recovered(self, recovery) -> None:
        """A step ended non-finite and the simulation went back to its checkpoint: log it, count
        it, and mirror the reverted parameters."""
        text = recovery.describe()
        self._recoveries += 1
        self._last_recovery = (time.monotonic(), text)
        # (the simulated time, /clock and every stamp continue from the restored time: they run
        # back by back_s, which this log line and /diagnostics say; docs/NODE.md)
        self._last_recovery_back = (float(recovery.back_s), int(recovery.back_steps))
        self.log.error(text)
        if recovery.reverted:
            self.outputs.mirror({name: old for name, (_, old) in recovery.reverted.items()})


def same_value(name: str, value, current) -> bool:
    """Whether setting `name` to `value` changes nothing (a device name resolving to the device
    it runs on counts as the same)."""
    if name == "solver.device":
        return check_device(value) == check_device(current)
    return value == current

