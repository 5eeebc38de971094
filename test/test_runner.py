"""The node's simulation thread without ROS (`csm_ros.runner`): inbox, requests, snapshots.

A recording `Outputs` stands in for the ROS publishers, so these run without a ROS graph.
"""

from __future__ import annotations

import dataclasses
import threading
import time

import pytest

from csm_ros.runner.runner import Runner, build_simulation
from csm_ros.runner.snapshot import Snapshot
from csm_ros.scenes import load_scene
from csm_ros.solver import scene_params
from csm_ros.solver.commands.control import CommandError


class Recorder:
    """`Outputs` that records what the runner called, and on which thread."""

    def __init__(self):
        self.calls: list[tuple[str, str]] = []
        self.mirrored: dict = {}
        self.failures: list[str] = []
        self.steps = 0

    def _note(self, what):
        self.calls.append((what, threading.current_thread().name))

    def restarted(self, sim):
        self._note("restarted")

    def before_step(self, sim, t_end):
        self._note("before_step")

    def after_step(self, sim, report):
        self.steps += 1
        self._note("after_step")

    def paused(self, sim):
        self._note("paused")

    def params_changed(self, sim, changes):
        self._note("params_changed")

    def mirror(self, values):
        self.mirrored.update(values)

    def failed(self, message):
        self.failures.append(message)


class Log:
    def __init__(self):
        self.lines = []

    def info(self, m):
        self.lines.append(("info", m))

    def warning(self, m):
        self.lines.append(("warning", m))

    def error(self, m):
        self.lines.append(("error", m))


def wait(cond, timeout=30.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if cond():
            return True
        time.sleep(0.01)
    return cond()


@pytest.fixture
def runner():
    scene = load_scene("bar")
    sim = build_simulation(scene, scene_params(scene, overrides={"solver.realtime_factor": 0.0}))
    out, log = Recorder(), Log()
    r = Runner(sim, "bar", outputs=out, logger=log, load_scene=load_scene)
    r.start()
    yield r, out, log
    r.stop()


class Impulse:
    """A command as the ROS layer makes them: `topic` and `apply(control, time)`."""

    topic = "impulse"

    def __init__(self, fail=False):
        self.fail, self.applied_at = fail, None

    def apply(self, control, t):
        if self.fail:
            raise CommandError("refused on purpose")
        self.applied_at = t
        control.add_impulse((0.0, 0.0, 0.0), 1.0, (0.0, 0.0, 0.1), (0.0, 0.0, 0.0))


def test_steps_publish_frozen_snapshots_on_the_simulation_thread(runner):
    r, out, _ = runner
    assert wait(lambda: r.snapshot.step >= 5)
    snap = r.snapshot
    assert isinstance(snap, Snapshot) and snap.scene == "bar" and snap.particles > 0
    with pytest.raises(dataclasses.FrozenInstanceError):
        snap.step = 0
    assert {thread for _, thread in out.calls} == {"csm_sim"}
    assert out.calls[0][0] == "restarted"


def test_parameters_and_commands_are_taken_at_a_step_boundary(runner):
    r, out, _ = runner
    r.change({"material.stiffness": 0.25})
    assert wait(lambda: r.snapshot.params.material_stiffness == 0.25)
    good, bad = Impulse(), Impulse(fail=True)
    r.queue(good)
    r.queue(bad)
    assert wait(lambda: r.intake.counts()["topics"]["impulse"][:2] == (1, 1))
    assert good.applied_at is not None
    assert "refused on purpose" in r.intake.counts()["last_rejection"]


def test_pause_step_and_reset_requests(runner):
    r, out, _ = runner
    assert r.submit("pause").success
    assert r.snapshot.paused
    before = r.snapshot.step
    req = r.submit("step")
    assert req.success and r.snapshot.step == before + 1
    time.sleep(0.2)
    assert r.snapshot.step == before + 1  # paused: no step of its own
    assert r.submit("reset").success and r.snapshot.step == 0 and r.snapshot.fractures_total == 0
    assert not r.submit("bogus").success
    assert r.submit("resume").success
    assert wait(lambda: r.snapshot.step > 2)


def test_a_scene_set_back_ends_on_the_scene_set_last(runner):
    """Set another scene and the running one back: whether the boundary came between the two
    (a reload of 'pile', then of 'bar') or not (no reload), a request made after them acts on
    'bar' (issue 24 bug 8)."""
    r, out, _ = runner
    assert r.submit("pause").success
    r.change_scene("pile")
    r.change_scene("bar")
    assert r.submit("step").success
    assert r.snapshot.scene == "bar" and r.snapshot.status == "running"
    r.change_scene("pile")
    assert wait(lambda: r.snapshot.scene == "pile")


def test_a_scene_set_while_a_reload_runs_loads_before_the_next_request(runner, monkeypatch):
    """'pile' is loading when 'bar' is set back: the request that follows is served on 'bar',
    not on 'pile' between the two reloads (a slow load once let a step in there, on CI)."""
    import csm_ros.runner.runner as runner_module

    r, out, _ = runner
    started, go = threading.Event(), threading.Event()
    real = runner_module.build_simulation

    def held(spec, params):
        if spec.name == "pile":
            started.set()
            assert go.wait(30.0)
        return real(spec, params)

    monkeypatch.setattr(runner_module, "build_simulation", held)
    assert r.submit("pause").success
    r.change_scene("pile")
    assert started.wait(30.0)  # the reload of 'pile' is under way on the simulation thread
    r.change_scene("bar")  # queued behind it
    answer = {}
    asker = threading.Thread(target=lambda: answer.setdefault("req", r.submit("step")))
    asker.start()
    assert wait(lambda: len(r._requests) == 1)  # the request waits in the queue while 'pile' loads
    go.set()
    asker.join(30.0)
    assert answer["req"].success
    assert r.snapshot.scene == "bar" and r.snapshot.status == "running" and r.snapshot.step == 1


def test_a_scene_that_cannot_load_keeps_the_old_one_and_mirrors_its_name(runner):
    r, out, log = runner
    r.change_scene("broken", spec=object())  # not a SceneSpec: the build fails on the thread
    assert wait(lambda: out.mirrored.get("scene") == "bar")
    assert r.snapshot.scene == "bar" and r.snapshot.status == "running"
    assert any(level == "error" and "could not load scene" in m for level, m in log.lines)


def test_the_diagnostics_side_never_resolves_the_fracture_stage(monkeypatch):
    """The executor builds /diagnostics from snapshots only: a step's lazy fracture results are
    resolved on the simulation thread (the old node resolved them from its timer, racing the
    step; issue 24 bug 5)."""
    from csm_ros.solver.step.solver import StepReport

    threads = set()
    original = StepReport._resolved

    def resolved(self):
        threads.add(threading.current_thread().name)
        return original(self)

    monkeypatch.setattr(StepReport, "_resolved", resolved)
    scene = load_scene("twisting_bar_fracture")
    sim = build_simulation(scene, scene_params(scene, overrides={"solver.realtime_factor": 0.0}))
    r = Runner(sim, "twisting_bar_fracture", outputs=Recorder(), logger=Log(), load_scene=load_scene)
    r.start()
    try:
        assert wait(lambda: r.snapshot.step >= 5)
        for _ in range(20):  # what the diagnostics timer reads, from this (another) thread
            snap = r.snapshot
            assert snap.fragments >= 1 and snap.fractures_total >= 0
    finally:
        r.stop()
    assert threads == {"csm_sim"}


def test_a_failing_step_stops_the_thread_and_reports(monkeypatch):
    scene = load_scene("bar")
    sim = build_simulation(scene, scene_params(scene, overrides={"solver.realtime_factor": 0.0}))
    out = Recorder()
    r = Runner(sim, "bar", outputs=out, logger=Log(), load_scene=load_scene)

    def boom(*a, **k):
        raise RuntimeError("device lost")

    monkeypatch.setattr(sim, "step", boom)
    r.start()
    try:
        assert wait(lambda: out.failures)
        assert "device lost" in out.failures[0] and r.failed
        assert r.snapshot.status.startswith("failed")
    finally:
        r.stop()


def test_fracture_counts_are_taken_when_a_step_has_arrived_never_waited_for(monkeypatch):
    """On a GPU a step's results reach the host steps later; reading them earlier waits for the
    device. The runner counts a step's fractures once its report has arrived, and never makes
    it wait."""
    from csm_ros.solver.step.solver import StepReport

    scene = load_scene("bar")
    sim = build_simulation(scene, scene_params(scene, overrides={"solver.realtime_factor": 0.0}))
    waited_on, issued = [], []

    def step(*a, **k):
        def resolve():
            waited_on.append(threading.current_thread().name)
            return ["event"], (sim.particle_count, sim.cluster_count, 2)
        report = StepReport(len(issued) + 1, 0.0, 0.1, resolve=resolve)
        issued.append(report)
        return report

    monkeypatch.setattr(sim, "step", step)
    r = Runner(sim, "bar", outputs=Recorder(), logger=Log(), load_scene=load_scene)
    r.start()
    try:
        assert wait(lambda: len(issued) >= 5)
        assert r.submit("pause").success
        assert r.snapshot.fractures_total == 0 and r.snapshot.fragments == 1
        arrived = list(issued)
        for report in arrived:  # (what the solver does when a step's row comes in)
            report._resolved()
        assert r.submit("step").success
        assert r.snapshot.fractures_total == len(arrived) and r.snapshot.fragments == 2
    finally:
        r.stop()
    assert "csm_sim" not in waited_on


def test_arrivals_are_taken_in_order_and_only_once_arrived():
    """`Arrivals` hands out reports oldest first up to the first not yet arrived (reading it
    would wait for the device), and all of them when asked to wait (paused)."""
    from csm_ros.runner.arrivals import Arrivals
    from csm_ros.solver.step.solver import StepReport

    waited = []

    def report(step):
        def resolve():
            waited.append(step)
            return [f"event {step}"], (1, 1, 1)
        return StepReport(step, 0.1 * step, 0.1, resolve=resolve)

    arrivals = Arrivals()
    reports = [report(k) for k in range(1, 5)]
    for r in reports:
        arrivals.add(r)
    assert arrivals.take() == [] and waited == []
    reports[0]._resolved()
    reports[2]._resolved()  # (arrived out of order: still taken after the second)
    assert arrivals.take() == [reports[0]] and len(arrivals) == 3
    reports[1]._resolved()
    assert arrivals.take() == [reports[1], reports[2]] and waited == [1, 3, 2]
    assert arrivals.take(wait=True) == [reports[3]] and [e for r in reports for e in r.fractures][-1] == "event 4"
    arrivals.add(report(5))
    arrivals.clear()
    assert len(arrivals) == 0 and arrivals.take(wait=True) == []


def test_dropped_proxy_planes_reach_the_snapshot_from_the_device_counter():
    """The count of split planes a full reference_2016 self-collision proxy could not take is
    a persistent device counter: it survives the per-step reset of the fracture counters,
    comes back with each step's mirror row, and is what the runner's snapshot reports
    (/diagnostics `proxy_planes_dropped`)."""
    from csm_ros.solver.kernels import topology_change as tk

    scene = load_scene("twisting_bar_fracture")
    sim = build_simulation(scene, scene_params(scene, overrides={"solver.realtime_factor": 0.0,
                                                                  "solver.profile": "reference_2016"}))
    sim.step()
    assert sim.planes_dropped == 0
    counters = sim.solver.fracture.counters
    c = counters.numpy()
    c[tk.PLANES_DROPPED] = 3  # (as three splits of clusters with full proxies would leave it)
    counters.assign(c)
    r = Runner(sim, "twisting_bar_fracture", outputs=Recorder(), logger=Log(), load_scene=load_scene)
    r.start()
    try:
        assert wait(lambda: r.snapshot is not None and r.snapshot.step >= 3)
        assert r.snapshot.planes_dropped == 3
    finally:
        r.stop()


def test_the_heap_is_settled_after_each_capture(monkeypatch):
    """Before its first step (full) and after each capture of the step graph (between frames;
    the younger generations only) the runner collects and freezes the heap
    (`runner.heap.settle`), so no full collection walks the scene's objects inside a later
    step; `settle` itself leaves the live objects frozen."""
    import gc

    from csm_ros.runner import heap

    calls = []
    monkeypatch.setattr(heap, "settle", lambda full=True: calls.append(full))
    scene = load_scene("bar")
    sim = build_simulation(scene, scene_params(scene, overrides={"solver.realtime_factor": 1.0}))
    r = Runner(sim, "bar", outputs=Recorder(), logger=Log(), load_scene=load_scene)
    r.start()
    try:
        assert wait(lambda: r.snapshot is not None and r.snapshot.graph_captures >= 1)
        assert calls[0] is True and calls[1:].count(False) == r.snapshot.graph_captures
    finally:
        r.stop()
    monkeypatch.undo()
    for full in (True, False):
        try:
            gc.unfreeze()
            heap.settle(full)
            assert gc.get_freeze_count() > 0
        finally:
            gc.unfreeze()
