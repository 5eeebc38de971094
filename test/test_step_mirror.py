"""The host learns what a step did without waiting for it (`solver/step/mirror.py`).

* A free-running loop of replayed steps reads nothing from the device between steps: every
  array read and every synchronisation is counted (Warp's own functions, patched), and none
  happens but the reads of the pinned mirrors the rows arrive in.
* The non-finite flag read late (the GPU's asynchrony emulated on the CPU with
  `StepMirror.visible_lag`) still restores a finite checkpoint, refuses the change that caused
  the failure and discards the steps submitted after the failing one.
"""

import warnings

import numpy as np
import pytest
import warp as wp

from factories import box_scene, ground, poison_after_change
from test_fracture import DEVICES, pulled_bar

from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.contact.colliders import Collider
from csm_ros.solver.step.mirror import MAX_LEAD, StepMirror
from csm_ros.solver.step.solver import CAPTURE_AFTER_STEPS


def dropped_box(device="cpu", **params):
    scene = box_scene(size=(0.6, 0.3, 0.3), spacing=0.06, n_clusters=6, planes=[ground(-0.5)],
                      params={"solver.device": device, "material.stiffness": 1.0, "material.damping": 0.1,
                              "material.max_stretch": 0.1, "solver.constraint_iterations": 8, **params})
    return Simulation(scene, scene_params(scene))


class DeviceReads:
    """Counts, while active, every `wp.array.numpy()` of an array that `allowed()` (called at
    each read) does not list, and every Warp synchronisation (device, stream, event, all)."""

    def __init__(self, monkeypatch, allowed):
        self.allowed = allowed
        self.reads: list[str] = []
        self.active = False
        numpy = wp.array.numpy

        def counted_numpy(arr):
            if self.active and not any(arr is a for a in self.allowed()):
                self.reads.append(f"numpy() of {arr.dtype} [{arr.shape}] on {arr.device}")
            return numpy(arr)
        monkeypatch.setattr(wp.array, "numpy", counted_numpy)
        for name in ("synchronize", "synchronize_device", "synchronize_stream", "synchronize_event"):
            original = getattr(wp, name)

            def counted(*a, _name=name, _original=original, **k):
                if self.active:
                    self.reads.append(_name)
                return _original(*a, **k)
            monkeypatch.setattr(wp, name, counted)


def mirror_buffers(sim, monkeypatch):
    """A function listing the host mirrors the solver reads between steps: the step rows' and
    every event ring mirror made so far (a growth makes a new one while the old one still has
    the rows of steps in flight)."""
    from csm_ros.solver.topology.fracture import FractureStage

    made = []
    allocate = FractureStage._allocate

    def recorded(stage):
        allocate(stage)
        made.append(stage.host_events)
    monkeypatch.setattr(FractureStage, "_allocate", recorded)
    if sim.solver.fracture is not None:
        made.append(sim.solver.fracture.host_events)
    return lambda: list(sim.solver.mirror.host_buffers()) + made


def with_colliders(device, **params):
    """The dropped box over a static box collider, with a grasping sphere moved into its top
    face by a pose sample every step (as a robot streams them)."""
    sim = dropped_box(device, **params)
    sim.control.add("table", Collider("box", (1.0, 0.2, 1.0), position=(0.0, -0.35, 0.0)))
    finger = Collider("sphere", (0.06,), position=(0.0, 0.25, 0.0), grasp=True)
    sim.control.add("finger", finger)
    dt = sim.params.solver_dt

    def step():
        t1 = sim.time + dt
        finger.accept_pose((0.0, max(0.0, 0.25 - 0.5 * t1), 0.0), (0.0, 0.0, 0.0, 1.0), t1)
        report = sim.step()
        arrived.extend(sim.solver.collider_stage.take_arrived())  # what the node publishes
        return report
    arrived = []
    return sim, step, arrived


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("case", ["elastic", "fracture", "colliders"])
def test_free_running_loop_reads_nothing_from_the_device_between_steps(monkeypatch, device, case):
    """Steps replayed from the graph read nothing; with fracture, not even across a buffer
    growth (the buffers grow ahead of need, their copies follow the steps on the device);
    with colliders moved every step, neither for their poses nor for their wrenches, which
    arrive for every step, with its index and end time; nor when checkpoints are taken
    (device copies, every 0.1 s here: several in the loop). (The buffers start at the same
    head-room on both, without the GPU's spare rows, so the pulled bar grows on both.)"""
    from csm_ros.solver.data import model

    monkeypatch.setattr(model, "CPU_PARTICLE_HEADROOM", model.CAPACITY_HEADROOM)
    monkeypatch.setattr(model, "GPU_SPARE_PARTICLES", 0)  # (so the GPU's buffers grow too)
    monkeypatch.setattr(model, "GPU_SPARE_CLUSTERS", 0)
    arrived = None
    every = {"solver.checkpoint_interval": 0.1}
    if case == "colliders":
        sim, step, arrived = with_colliders(device, **every)
    else:
        sim = dropped_box(device, **every) if case == "elastic" else pulled_bar(device, 0.05, **every)
        step = sim.step
    for _ in range(CAPTURE_AFTER_STEPS + 2):
        step()
    reads = DeviceReads(monkeypatch, mirror_buffers(sim, monkeypatch))
    waits, throttled = sim.solver.mirror.waits, sim.solver.mirror.throttle_waits
    grown = sim.solver.fracture.grown if case == "fracture" else 0
    first = sim.step_count + 1
    taken = sim.checkpoints.taken
    reports = []
    reads.active = True
    for _ in range(60):
        reports.append(step())
    reads.active = False
    # the one wait allowed: on a GPU, when the host is MAX_LEAD steps ahead, for the oldest of
    # them (the device still has the others queued, so it never idles); never on the CPU
    throttled = sim.solver.mirror.throttle_waits - throttled
    assert [r for r in reads.reads if r != "synchronize_event"] == []
    assert reads.reads.count("synchronize_event") == throttled
    assert sim.solver.mirror.waits == waits
    if device == "cpu":
        assert throttled == 0
    assert sim.solver.mirror.in_flight <= MAX_LEAD
    assert sim.checkpoints.taken - taken >= 5  # (60 steps of 1/60 s)
    launches = [r.launch for r in reports]
    fractures = sum(len(r.fractures) for r in reports)  # (resolving the reports afterwards waits)
    if arrived is not None:
        sim.solver.resolve()
        arrived += sim.solver.collider_stage.take_arrived()
        got = [a for a in arrived if a.step >= first]
        dt = sim.params.solver_dt
        assert [a.step for a in got] == list(range(first, first + 60))
        assert all(a.time == pytest.approx(a.step * dt, abs=1e-9) for a in got)
        assert sum(a.wrenches["table"].touching > 0 for a in got) > 30  # the box landed on the table
        assert max(a.wrenches["finger"].held for a in got) > 0  # and the finger holds its top
    if case in ("elastic", "colliders"):
        assert set(launches) == {"graph"}
    else:
        assert fractures > 0 and sim.solver.fracture.grown > grown  # it grew inside the loop
        assert launches.count("graph") >= 50
    assert all(r.recovery is None for r in reports) and np.isfinite(sim.positions()).all()


def test_rows_arrive_in_order_and_none_is_lost_however_late():
    """Rows read late (up to the lead) come back in step order, each once, with its own step."""
    sim = dropped_box()
    mirror = sim.solver.mirror
    seen = []
    real_adopt = sim.solver._adopt

    def adopt(rows):
        seen.extend(step for step, _, _ in rows)
        real_adopt(rows)
    sim.solver._adopt = adopt
    try:
        StepMirror.visible_lag = MAX_LEAD - 1
        for _ in range(12):
            sim.step()
            assert mirror.in_flight <= MAX_LEAD
        sim.solver.resolve()
    finally:
        StepMirror.visible_lag = 0
    assert seen == list(range(1, 13))


@pytest.mark.parametrize("lag", [1, 2])
def test_a_late_nonfinite_flag_restores_the_checkpoint_and_refuses_the_change(monkeypatch, lag):
    """A step that turns the state non-finite (forced), seen `lag` steps late: the simulation
    goes back to the checkpoint of the last change (older than the failing step), reverts the
    change and discards the steps it ran after the failing one."""
    monkeypatch.setattr(StepMirror, "visible_lag", lag)
    sim = dropped_box()
    before = poison_after_change(sim, particle=3)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for _ in range(lag):  # steps 6 .. 5 + lag: the flag of step 6 has not arrived yet
            assert sim.step().recovery is None
    with pytest.warns(RuntimeWarning, match="non-finite.*step 6 .*checkpoint of step 5.*material.stiffness"):
        report = sim.step()
    rec = report.recovery
    assert rec is not None and rec.step == 6 and rec.restored_step == 5
    assert report.step == 6 + lag  # the report of the step during which the host learnt of it
    assert rec.reverted == {"material.stiffness": (0.5, 1.0)}
    assert sim.recoveries == 1 and sim.params.material_stiffness == 1.0
    assert sim.step_count == 5 and np.array_equal(sim.positions(), before)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for _ in range(2 * lag + 3):
            assert sim.step().recovery is None
    assert np.isfinite(sim.positions()).all() and sim.step_count == 5 + 2 * lag + 3


def test_a_change_while_a_failed_step_is_in_flight_recovers_first(monkeypatch):
    """A parameter change made before the host has seen that a step failed: the change the
    failure ran under is refused, the new change applies to the restored state, and the next
    step's report carries the recovery; no checkpoint of the non-finite state is ever taken."""
    monkeypatch.setattr(StepMirror, "visible_lag", 2)
    sim = dropped_box()
    before = poison_after_change(sim, particle=0)
    assert sim.step().recovery is None  # step 6 failed; its flag is still in flight
    with pytest.warns(RuntimeWarning, match="non-finite.*step 6 .*checkpoint of step 5"):
        sim.update_params(**{"material.damping": 0.2})
    assert sim.params.material_stiffness == 1.0 and sim.params.material_damping == 0.2
    assert sim.step_count == 5 and np.array_equal(sim.positions(), before)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        report = sim.step()
        assert report.recovery is not None and report.recovery.reverted == {"material.stiffness": (0.5, 1.0)}
        for _ in range(6):
            assert sim.step().recovery is None
    assert np.isfinite(sim.positions()).all() and sim.recoveries == 1


@pytest.mark.parametrize("device", DEVICES)
def test_recovery_from_the_flag_however_late_it_arrives(device):
    """On every device, with the real asynchrony (none on the CPU, up to `MAX_LEAD` steps on a
    GPU): a failing step is found within `MAX_LEAD` further steps without any wait, and the
    recovery restores the checkpoint, reverts the change and reports the failing step."""
    sim = dropped_box(device)
    before = poison_after_change(sim, particle=3)
    mirror = sim.solver.mirror
    waits = mirror.waits
    recovery = None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(MAX_LEAD + 1):
            recovery = sim.step().recovery
            if recovery is not None:
                break
    assert recovery is not None and recovery.step == 6 and recovery.restored_step == 5
    assert recovery.reverted == {"material.stiffness": (0.5, 1.0)}
    assert mirror.waits == waits  # found without waiting for a step
    assert sim.step_count == 5 and np.array_equal(sim.positions(), before)
    for _ in range(5):
        assert sim.step().recovery is None
    assert np.isfinite(sim.positions()).all()


@pytest.mark.parametrize("lag", [1, 2])
def test_collider_wrenches_read_late_carry_their_own_step(monkeypatch, lag):
    """With the rows arriving `lag` steps late, each step's wrenches still arrive once, in
    order, stamped with their own step and end time, and equal to those of the same run read
    at once (the lag changes when the host reads, not what the device computed)."""
    def run():
        sim, step, arrived = with_colliders("cpu")
        for _ in range(40):
            step()
        sim.solver.resolve()
        arrived += sim.solver.collider_stage.take_arrived()
        return sim, arrived
    _, at_once = run()
    monkeypatch.setattr(StepMirror, "visible_lag", lag)
    late_sim, late = run()
    assert [a.step for a in late] == list(range(1, 41)) == [a.step for a in at_once]
    dt = late_sim.params.solver_dt
    for a, b in zip(late, at_once):
        assert a.time == pytest.approx(a.step * dt, abs=1e-9) and a.time == b.time
        for name in ("table", "finger"):
            np.testing.assert_allclose(a.wrenches[name].force, b.wrenches[name].force, rtol=1e-9, atol=1e-12)
            assert (a.wrenches[name].touching, a.wrenches[name].held) == (b.wrenches[name].touching,
                                                                          b.wrenches[name].held)
    forces = np.array([a.wrenches["table"].force[1] for a in late])
    assert np.ptp(forces) > 0.0  # the steps differ (a landing), so a wrong step would show


def test_collider_wrenches_arrive_lagged_while_stepping(monkeypatch):
    """While stepping with rows `MAX_LEAD - 1` steps late, after step k the newest wrenches
    are those of step k - lag (the host never waited for them)."""
    monkeypatch.setattr(StepMirror, "visible_lag", MAX_LEAD - 1)
    sim, step, arrived = with_colliders("cpu")
    for _ in range(10):
        step()
        latest = sim.solver.collider_stage.latest
        assert (latest.step if latest is not None else 0) == max(0, sim.step_count - (MAX_LEAD - 1))
    assert sim.solver.mirror.waits == 0
