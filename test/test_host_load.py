"""The automatic host-thread count (``solver.cpu_threads`` = 0) follows the cores other
processes leave free (`solver.step.host_load`): the arithmetic, the ``/proc/stat`` reading,
the readings that must agree before the count changes, and a running simulation that drops
to fewer threads and back, captured again each time and bit-identical to one that never did."""

import os
import sys

import numpy as np
import pytest

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.step import host_load, host_threads


def test_free_cores_take_away_what_other_processes_used():
    f = host_load.free_cores_of
    assert f(2, busy_s=2.0, own_s=1.0, wall_s=1.0) == 1  # a busy loop on the other core
    assert f(2, busy_s=1.0, own_s=1.0, wall_s=1.0) == 2  # only this process
    assert f(2, busy_s=0.8, own_s=0.4, wall_s=1.0) == 2  # 0.4 of a core taken: rounds to 2
    assert f(2, busy_s=1.2, own_s=0.6, wall_s=1.0) == 1  # 0.6 taken
    # the count in use is kept within the dead band around it
    assert f(2, busy_s=1.2, own_s=0.6, wall_s=1.0, current=2) == 2  # 0.6 taken: 1.4 free, near 2
    assert f(2, busy_s=1.8, own_s=1.0, wall_s=1.0, current=2) == 1  # 0.8 taken
    assert f(2, busy_s=1.7, own_s=1.0, wall_s=1.0, current=1) == 1  # 0.7 taken: 1.3 free, near 1
    assert f(2, busy_s=1.2, own_s=1.0, wall_s=1.0, current=1) == 2  # 0.2 taken
    assert f(16, busy_s=2.0, own_s=1.0, wall_s=1.0, current=16) == 15  # a whole core taken
    assert f(16, busy_s=8.0, own_s=2.0, wall_s=0.5) == 4  # 12 cores taken over half a second
    assert f(2, busy_s=9.0, own_s=0.0, wall_s=1.0) == 1  # at least one
    assert f(2, busy_s=0.5, own_s=0.9, wall_s=1.0) == 2  # own time counted in another tick: none taken
    assert f(4, busy_s=1.0, own_s=0.0, wall_s=0.0) == 4  # no time passed: every core


def test_proc_stat_busy_time_of_the_chosen_cpus(tmp_path):
    hz = float(os.sysconf("SC_CLK_TCK")) if hasattr(os, "sysconf") else 100.0
    stat = tmp_path / "stat"
    stat.write_text("cpu  999 0 999 999 0 0 0 0 0 0\n"
                    "cpu0 10 1 20 500 7 2 3 4 0 0\n"
                    "cpu1 30 0 40 900 1 0 0 0 0 0\n"
                    "intr 12345\n")
    # busy: user nice system irq softirq steal (idle and iowait left out)
    assert host_load.read_busy_seconds([0], str(stat)) == pytest.approx((10 + 1 + 20 + 2 + 3 + 4) / hz)
    assert host_load.read_busy_seconds([0, 1], str(stat)) == pytest.approx((40 + 70) / hz)
    assert host_load.read_busy_seconds([5], str(stat)) is None  # none of them listed
    assert host_load.read_busy_seconds([0], str(tmp_path / "missing")) is None
    stat.write_text("cpu0 10 x 20 500\n")
    assert host_load.read_busy_seconds([0], str(stat)) is None  # malformed


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="/proc/stat is Linux's")
def test_this_machines_busy_time_is_read_and_grows():
    cpus = host_load.process_cpus()
    a = host_load.read_busy_seconds(cpus)
    sum(i * i for i in range(200_000))  # (some CPU time)
    b = host_load.read_busy_seconds(cpus)
    assert a is not None and b is not None and 0.0 < a <= b


class FakeHost:
    """A clock, the busy seconds of two cores and this process's CPU seconds, advanced by hand."""

    def __init__(self):
        self.now, self.busy, self.own = 0.0, 0.0, 0.0

    def advance(self, wall_s: float, others_cores: float, own_cores: float) -> None:
        self.now += wall_s
        self.busy += wall_s * (others_cores + own_cores)
        self.own += wall_s * own_cores

    def load(self) -> host_load.HostLoad:
        return host_load.HostLoad(read_busy=lambda cpus: self.busy, own_cpu=lambda: self.own,
                                  clock=lambda: self.now, cpus=[0, 1])


def test_the_count_changes_only_when_readings_agree():
    host = FakeHost()
    load = host.load()
    assert load.free_cores() == 2  # (the first reading has nothing to compare with)
    host.advance(0.1, 1.0, 1.0)
    assert load.free_cores() == 2 and load.readings == 0  # sooner than SAMPLE_S: not read
    host.advance(host_load.SAMPLE_S, 1.0, 1.0)
    assert load.free_cores() == 2 and load.readings == 1  # one reading says 1: not yet
    host.advance(host_load.SAMPLE_S, 0.0, 2.0)
    assert load.free_cores() == 2  # the burst is over before readings agreed
    for _ in range(host_load.HOLD_READINGS):
        host.advance(host_load.SAMPLE_S, 1.0, 1.0)
        load.free_cores()
    assert load.count == 1  # a core taken for HOLD_READINGS readings in a row
    for _ in range(host_load.HOLD_READINGS):
        host.advance(host_load.SAMPLE_S, 0.0, 1.0)
        load.free_cores()
    assert load.count == 2  # free again


def test_a_changed_affinity_mask_starts_the_count_afresh(monkeypatch):
    host = FakeHost()
    mask = {"cpus": [0, 1]}
    monkeypatch.setattr(host_load, "process_cpus", lambda: list(mask["cpus"]))
    load = host_load.HostLoad(read_busy=lambda cpus: host.busy, own_cpu=lambda: host.own, clock=lambda: host.now)
    load.free_cores()
    for _ in range(host_load.HOLD_READINGS):
        host.advance(host_load.SAMPLE_S, 1.0, 1.0)
        load.free_cores()
    assert load.count == 1 and load.cpus == [0, 1]
    mask["cpus"] = [0, 1, 2, 3]
    host.advance(host_load.SAMPLE_S, 1.0, 1.0)
    assert load.free_cores() == 4 and load.cpus == [0, 1, 2, 3]  # every core of the new mask, until readings say


def test_unreadable_host_counts_every_core_free():
    tries, now = [], [0.0]

    def unreadable(cpus):
        tries.append(now[0])
        return None

    load = host_load.HostLoad(read_busy=unreadable, own_cpu=lambda: 0.0, clock=lambda: now[0], cpus=[0, 1, 2])
    for _ in range(10):
        assert load.free_cores() == 3
        now[0] += 0.1
    assert len(tries) == 2  # (tried again only after SAMPLE_S, not at every step)


def test_automatic_threads_follow_the_free_cores_while_running(monkeypatch):
    """``solver.cpu_threads`` = 0 with 3 free cores: 3 threads while they are free, 1 while
    other processes take two, 3 again after; each change is captured again, and the state is
    bit-identical to a simulation on one thread throughout; the way back to 3 replays the step
    captured for 3 before (kept as the spare), without a capture. An explicit count ignores the
    load."""
    free = {"n": 3}

    class Load:
        def free_cores(self):
            return free["n"]

    monkeypatch.setattr(host_load, "shared", lambda: Load())
    scene, _ = load_bench_scene("projectile_plate_brittle")
    fixed, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
    auto, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 0})
    pinned, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 2})
    parts, pinned_parts, launches = [], [], []
    for k in range(36):
        free["n"] = 1 if 12 <= k < 24 else 3
        fixed.step()
        launches.append(auto.step().launch)
        pinned.step()
        for sim, out in ((auto, parts), (pinned, pinned_parts)):
            g = sim.solver._graph
            out.append(g.parts if isinstance(g, host_threads.ThreadedGraph) else (1 if g is not None else 0))
    assert 3 in parts[:12] and set(parts[12:24]) == {1} and set(parts[24:]) == {3}
    assert launches.count("capture") == 2 and launches[12] == "capture" and launches[24] == "graph"
    assert set(pinned_parts[4:]) == {2}
    for sim in (auto, pinned):
        assert np.array_equal(fixed.positions(), sim.positions())
        assert np.array_equal(fixed.velocities(), sim.velocities())
