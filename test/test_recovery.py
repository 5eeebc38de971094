"""Recovery from a non-finite state goes back a bounded distance (`step/checkpoint.py`).

* A NaN at 5.5 s of simulated time without any parameter change goes back at most about
  ``solver.checkpoint_interval`` (not to t = 0), and the `Recovery` says exactly how far.
* A checkpoint stays valid across buffer growth and topology changes (fracture) between it and
  the failure: the recovery restores the state of its step exactly.
* A step rolled back because it failed reports no fracture events (issue 24, bug 2).
"""

import warnings

import numpy as np
import pytest

from test_fracture import DEVICES, pulled_bar
from test_step_mirror import dropped_box

from csm_ros.solver.step.mirror import MAX_LEAD, StepMirror
from csm_ros.solver.topology.splitting import check_topology


def poison_velocity(sim, particle: int = 3) -> None:
    """Put a NaN into one particle's velocity, as if a kernel of the coming step had blown up."""
    v = sim.state.particle_qd.numpy()
    v[particle] = (np.nan, 0.0, 0.0)
    sim.state.particle_qd.assign(v)


def step_until_recovery(sim, steps: int = MAX_LEAD + 1):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for _ in range(steps):
            report = sim.step()
            if report.recovery is not None:
                return report
    raise AssertionError(f"no recovery within {steps} steps")


#: (device, rows seen this many steps late: a GPU's asynchrony emulated on the CPU)
CASES = [("cpu", 0), ("cpu", 2)] + [(d, 0) for d in DEVICES if d != "cpu"]


@pytest.mark.parametrize("device, lag", CASES)
def test_nan_after_5_s_goes_back_within_the_interval(monkeypatch, device, lag):
    """Without parameter changes, a failure at t = 5.5 s restores a checkpoint at most one
    interval (plus the steps the host may run ahead of the device before it can confirm one)
    older than the failing step, not the initial state; the reported distance is the distance
    the simulation really went back, in seconds and steps."""
    monkeypatch.setattr(StepMirror, "visible_lag", lag)
    sim = dropped_box(device)
    interval, dt = float(sim.params.solver_checkpoint_interval), float(sim.params.solver_dt)
    assert interval == 1.0  # (the default)
    positions = {}
    steps = 330  # 5.5 s (between two checkpoints)
    for _ in range(steps):
        sim.step()
        if sim.step_count > steps - 2 * interval / dt:
            positions[sim.step_count] = sim.positions()
    assert sim.recoveries == 0
    poison_velocity(sim)
    report = step_until_recovery(sim)
    rec = report.recovery
    slack = (MAX_LEAD + 1) * dt + 1e-9
    assert rec.step == steps + 1 and rec.reverted == {}
    assert rec.restored_step > 0 and rec.time - rec.restored_time <= interval + slack
    assert rec.restored_time >= steps * dt - interval - slack
    # the simulation is where the recovery says, and the distance is from the newest step
    assert sim.step_count == rec.restored_step and sim.time == pytest.approx(rec.restored_time, abs=1e-12)
    assert rec.from_step == report.step and rec.back_steps == report.step - sim.step_count
    assert rec.back_s == pytest.approx(report.time - sim.time, abs=1e-9)
    assert rec.back_s == pytest.approx(rec.back_steps * dt, rel=1e-6)
    assert f"{rec.back_steps} steps back" in rec.describe()
    assert np.array_equal(sim.positions(), positions[rec.restored_step])
    assert sim.recoveries == 1
    for _ in range(10):
        assert sim.step().recovery is None
    assert np.isfinite(sim.positions()).all()


@pytest.mark.parametrize("device", DEVICES)
def test_checkpoint_survives_buffer_growth_and_topology_changes(device, monkeypatch):
    """Fail right after the buffers grew and the topology changed since the newest confirmed
    checkpoint: the recovery restores that checkpoint's state exactly (positions, counts, a
    consistent topology) into the grown buffers, and the simulation goes on fracturing."""
    from csm_ros.solver.data import model as model_module

    # (the buffers start at the same head-room on both, without the GPU's spare rows, so they
    # grow on both; on a GPU the checkpoints' captured copies are captured again after a growth)
    monkeypatch.setattr(model_module, "CPU_CLUSTER_HEADROOM", model_module.CAPACITY_HEADROOM)
    monkeypatch.setattr(model_module, "CPU_PARTICLE_HEADROOM", model_module.CAPACITY_HEADROOM)
    monkeypatch.setattr(model_module, "GPU_SPARE_PARTICLES", 0)
    monkeypatch.setattr(model_module, "GPU_SPARE_CLUSTERS", 0)
    # (a checkpoint every 2 steps: the bar's buffers grow within its first dozen steps, how often
    # after which step depends on how the tear goes, which depends on the contacts)
    sim = pulled_bar(device, 0.05, **{"solver.checkpoint_interval": 2.0 / 60.0})
    positions, counts = {}, {}
    found = False
    for _ in range(200):
        report = sim.step()
        positions[sim.step_count] = sim.positions()
        counts[sim.step_count] = (report.particle_count, report.cluster_count)
        ckpt = sim.checkpoints.confirmed
        if ckpt.step > 0 and ckpt.capacities != sim.model.capacities and counts.get(ckpt.step) != counts[sim.step_count]:
            found = True
            break
    assert found, "the bar never grew its buffers after a checkpoint"
    grown = sim.model.capacities
    restored = ckpt.step
    poison_velocity(sim, particle=0)
    rec = step_until_recovery(sim).recovery
    assert rec.restored_step == restored and sim.step_count == restored
    # (restored into the buffers in force: the grown ones, or larger where the failing step
    # grew them again before its launch)
    assert all(c >= g for c, g in zip(sim.model.capacities, grown))
    assert (sim.particle_count, sim.cluster_count) == counts[restored]
    assert np.array_equal(sim.positions(), positions[restored])
    assert check_topology(sim.state.topology.host()) == []
    events = 0
    for _ in range(40):
        report = sim.step()
        assert report.recovery is None
        events += len(report.fractures)
    assert np.isfinite(sim.positions()).all() and sim.recoveries == 1
    assert sim.step_count == restored + 40


@pytest.mark.parametrize("device, lag", CASES)
def test_a_rolled_back_step_reports_no_fractures(monkeypatch, device, lag):
    """A step that fractured but failed (its non-finite flag forced, seen `lag` steps late on
    the CPU, whenever it arrives on a GPU) is discarded with the steps after it: none of their
    reports has fracture events, the one carrying the recovery has the restored state's counts."""
    sim = pulled_bar(device, 0.05)
    for _ in range(60):
        before = sim.snapshot()
        if sim.step().fractures:
            break
    else:
        raise AssertionError("the bar never fractured")
    sim.restore(before)  # (the step that fractures comes next)
    monkeypatch.setattr(StepMirror, "visible_lag", lag)
    failing = sim.solver
    failing._nonfinite.fill_(1)  # (as if the coming step had left a NaN)
    reports = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        while not reports or reports[-1].recovery is None:
            assert len(reports) <= MAX_LEAD, "no recovery"
            reports.append(sim.step())
    if device == "cpu":
        assert len(reports) == lag + 1
    assert failing.fracture.result(before.step + 1)["events"]  # the discarded step did fracture
    assert [r.fractures for r in reports] == [[]] * len(reports)
    last = reports[-1]
    assert last.recovery.step == before.step + 1
    assert (last.particle_count, last.cluster_count, last.fragment_count) == (
        sim.particle_count, sim.cluster_count, sim.solver.fragment_count)


@pytest.mark.parametrize("device", DEVICES)
def test_a_checkpoint_after_a_growth_keeps_the_confirmed_one(device, monkeypatch):
    """The buffers grew since the confirmed checkpoint (its slot no longer fits the model):
    taking the next, pending one leaves the confirmed slot as it was (a recovery may still need
    it) rather than reallocating it to fit."""
    from csm_ros.solver.step.checkpoint import Checkpoint

    sim = dropped_box(device)
    for _ in range(5):
        sim.step()
    sim.solver.resolve()
    sim.checkpoints.take(sim, confirmed=True)
    confirmed = sim.checkpoints.confirmed
    positions, step = confirmed.state.particle_q.numpy().copy(), confirmed.step
    monkeypatch.setattr(Checkpoint, "fits", lambda self, model: self is not confirmed)
    for _ in range(3):
        sim.step()
    sim.checkpoints.take(sim, confirmed=False)
    assert sim.checkpoints.confirmed is confirmed and confirmed.step == step
    np.testing.assert_array_equal(confirmed.state.particle_q.numpy(), positions)
    assert not np.array_equal(sim.positions(), positions)  # (the pending one is of a later state)
