"""Marker construction and real-time pacing logic."""

import numpy as np
import pytest
from std_msgs.msg import Header
from visualization_msgs.msg import Marker

from csm_ros.ros import markers as mk
from csm_ros.runner.pacing import Pacer, RateMeter


def _rotate_z(q):
    x, y, z, w = q.x, q.y, q.z, q.w
    return np.array([2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)])


@pytest.mark.parametrize("n", [(0, 0, 1), (0, 0, -1), (1, 0, 0), (0, 3, 0), (1, -2, 0.5)])
def test_quaternion_from_z(n):
    q = mk.quaternion_from_z(n)
    assert abs(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2 - 1) < 1e-12
    np.testing.assert_allclose(_rotate_z(q), np.asarray(n) / np.linalg.norm(n), atol=1e-12)


def test_markers():
    h = Header(frame_id="world")

    class E:
        location, normal = (1.0, 2.0, 3.0), (0.0, 1.0, 0.0)
    ms = mk.fracture_markers(h, [E(), E()], first_id=5, size=0.2, lifetime=1.5)
    assert [m.id for m in ms] == [5, 6] and all(m.ns == mk.NS_FRACTURES for m in ms)
    assert ms[0].type == Marker.CYLINDER and ms[0].scale.x == pytest.approx(0.2)
    assert (ms[0].lifetime.sec, ms[0].lifetime.nanosec) == (1, 500_000_000)
    np.testing.assert_allclose(_rotate_z(ms[0].pose.orientation), (0, 1, 0), atol=1e-12)
    p = mk.plane_marker(h, 0, (0, -1, 0), (0, 1, 0), size=4.0, name="floor")
    assert p.type == Marker.CUBE and p.pose.position.y == -1 and p.scale.x == 4.0 and p.text == "floor"
    s = mk.projectile_marker(h, 3, (0, 1, 0), 0.1)
    assert s.type == Marker.SPHERE and s.scale.z == pytest.approx(0.2)
    assert mk.delete_all(h).action == Marker.DELETEALL
    assert len(mk.marker_array(ms).markers) == 2


class FakeClock:
    def __init__(self):
        self.t = 100.0

    def __call__(self):
        return self.t


def test_pacer_keeps_schedule():
    c = FakeClock()
    p = Pacer(clock=c)
    assert p.delay(0.0, 1.0) == 0.0          # anchors
    c.t += 0.004                              # a 4 ms step of 10 ms simulated time
    assert p.delay(0.01, 1.0) == pytest.approx(0.006)
    assert p.delay(0.01, 2.0) == 0.0          # factor change re-anchors
    c.t += 0.001
    assert p.delay(0.03, 2.0) == pytest.approx(0.009)
    assert p.delay(5.0, 0.0) == 0.0           # 0: as fast as possible


def test_pacer_drops_backlog_when_slow():
    c = FakeClock()
    p = Pacer(max_lag=0.25, clock=c)
    p.delay(0.0, 1.0)
    t_sim = 0.0
    for _ in range(100):                      # each 10 ms step takes 50 ms of wall time
        c.t += 0.05
        t_sim += 0.01
        assert p.delay(t_sim, 1.0) == 0.0
    assert p.behind_count > 0
    # the backlog is bounded by max_lag: once the solver is fast again (1 ms per 10 ms step) it
    # is paced within max_lag / 9 ms steps instead of racing through 0.5 s of accumulated lag
    for fast_steps in range(1, 100):
        c.t += 0.001
        t_sim += 0.01
        if p.delay(t_sim, 1.0) > 0.0:
            break
    assert fast_steps <= 0.25 / 0.009 + 1


def test_rate_meter():
    c = FakeClock()
    m = RateMeter(clock=c)
    for _ in range(10):
        m.add_step(0.01, 2.0, fractures=1)
    m.add_publish(1.0)
    c.t += 0.2
    s = m.take()
    assert s["realtime_factor"] == pytest.approx(0.5)
    assert s["steps"] == 10 and s["fractures"] == 10 and s["step_ms_mean"] == pytest.approx(2.0)
    c.t += 1.0
    assert m.take()["steps"] == 0
