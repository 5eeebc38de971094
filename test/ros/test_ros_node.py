"""The real `csm_node` executable in a subprocess, driven by a real rclpy client node.

One node (a tiny fracture scene on the CPU) serves the tests of this module in file order;
tests that change its state put it back (pause state, parameters) or reset it.
"""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from nav_msgs.msg import Odometry
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import Marker, MarkerArray

from csm_ros.ros.pointcloud import cloud_to_array
from ros_testing import REPO, Client, NodeProcess, running_node, set_message_fields
from scene_files import write_tiny_scene

NODE = "/csm_node"
DT = 1.0 / 60.0


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    return write_tiny_scene(tmp_path_factory.mktemp("scenes") / "tiny.yaml")


@pytest.fixture(scope="module")
def node(scene_file):
    yield from running_node("-p", f"scene:={scene_file}", "-p", "solver.device:=cpu")


@pytest.fixture(scope="module")
def client(node):
    c = Client()
    yield c
    c.close()


@pytest.fixture(scope="module")
def points(client):
    return client.listen(PointCloud2, "points")


@pytest.fixture(scope="module")
def diagnostics(client):
    return client.listen(DiagnosticArray, "/diagnostics")


def t_of(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


def xyz(msg) -> np.ndarray:
    a = cloud_to_array(msg)
    return np.stack([a["x"], a["y"], a["z"]], -1)


def diag_values(msg) -> dict:
    (status,) = [s for s in msg.status if s.name.startswith(NODE + ":")]
    return {kv.key: kv.value for kv in status.values} | {"_level": status.level, "_message": status.message}


def fresh_diag(diagnostics, timeout=10.0) -> dict:
    """Values of a diagnostics message published after this call."""
    n = len(diagnostics.messages)
    return diag_values(diagnostics.wait(lambda m: len(m) > n + 1, timeout)[-1])


def pause(client, on: bool):
    r = client.call(SetBool, f"{NODE}/pause", SetBool.Request(data=on))
    assert r.success, r.message


def step(client) -> str:
    r = client.call(Trigger, f"{NODE}/step")
    assert r.success, r.message
    return r.message


def reset(client):
    r = client.call(Trigger, f"{NODE}/reset")
    assert r.success, r.message


def cloud_at(points, t: float, timeout=10.0):
    """The cloud stamped `t` (within 1 us)."""
    msgs = points.wait(lambda m: any(abs(t_of(x.header.stamp) - t) < 1e-6 for x in m), timeout)
    return [x for x in msgs if abs(t_of(x.header.stamp) - t) < 1e-6][-1]


def reference_positions(scene_file, steps: int, **overrides) -> np.ndarray:
    """The solver run in this process: the state the node must publish after `steps` steps."""
    from csm_ros.scenes import load_scene
    from csm_ros.solver import Simulation, scene_params
    scene = load_scene(str(scene_file))
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu", **overrides}))
    for _ in range(steps):
        sim.step()
    return sim.positions()


# -- streaming ---------------------------------------------------------------------------------------
def test_nothing_packed_without_subscribers(diagnostics):
    """Runs before any test subscribes to points: no cloud has been packed or published."""
    d = fresh_diag(diagnostics, 15)
    assert int(d["step"]) > 0 and d["points_subscribers"] == "0"
    assert d["clouds_published"] == "0" and float(d["publish_ms_mean"]) == 0.0


def test_points_fields_count_and_stamps(points, scene_file):
    msgs = points.wait(lambda m: len(m) >= 10, 60)
    msg = msgs[-1]
    fields = [(f.name, f.offset, f.datatype) for f in msg.fields]
    assert fields[:3] == [("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32), ("z", 8, PointField.FLOAT32)]
    assert [f[0] for f in fields[3:]] == ["fragment", "cluster", "strain", "rgb"]
    assert msg.height == 1 and msg.header.frame_id == "world" and not msg.is_bigendian
    from csm_ros.scenes import load_scene
    assert msg.width == load_scene(str(scene_file)).particle_count
    assert len(msg.data) == msg.width * msg.point_step
    stamps = [t_of(m.header.stamp) for m in msgs[-10:]]
    steps = np.diff(stamps) / DT
    assert np.all(steps > 0.5) and np.allclose(steps, np.round(steps), atol=1e-3)  # whole steps of dt


def test_clock_follows_sim_time(client, points):
    clock = client.listen(Clock, "/clock")
    msgs = clock.wait(lambda m: len(m) >= 5, 20)
    ts = [t_of(m.clock) for m in msgs]
    assert all(b > a for a, b in zip(ts, ts[1:]))
    assert abs(ts[-1] - t_of(points.latest().header.stamp)) < 1.0


def test_realtime_pacing_and_diagnostics(diagnostics):
    d = fresh_diag(diagnostics, 10)
    assert d["scene"] and d["device"] == "cpu" and d["paused"] == "False"
    assert 0.8 < float(d["realtime_factor_achieved"]) < 1.2, d
    assert d["_level"] == DiagnosticStatus.OK, d
    for key in ("step_ms_mean", "particles", "clusters", "fragments", "fractures_total", "rejected_commands",
                "particle_buffer_use"):
        assert key in d


def test_as_fast_as_possible_and_falling_behind(client, diagnostics):
    """0 runs unpaced; an unreachable factor WARNs and drops the backlog instead of catching up."""
    try:
        (r,) = client.set_parameters(NODE, {"solver.realtime_factor": 0.0})
        assert r.successful, r.reason
        fresh_diag(diagnostics)
        assert float(fresh_diag(diagnostics)["realtime_factor_achieved"]) > 2.0
        (r,) = client.set_parameters(NODE, {"solver.realtime_factor": 1000.0})
        assert r.successful, r.reason
        fresh_diag(diagnostics)
        d = fresh_diag(diagnostics)
        assert d["_level"] == DiagnosticStatus.WARN and "cannot keep up" in d["_message"], d
        assert int(d["fell_behind_count"]) > 0
    finally:
        (r,) = client.set_parameters(NODE, {"solver.realtime_factor": 1.0})
        assert r.successful, r.reason
    fresh_diag(diagnostics)
    d = fresh_diag(diagnostics)  # back on schedule at once: no backlog to work off
    assert 0.8 < float(d["realtime_factor_achieved"]) < 1.2 and d["_level"] == DiagnosticStatus.OK, d


def test_pause_reset_step_publish_the_solver_state(client, points, scene_file):
    pause(client, True)
    reset(client)
    cloud_at(points, 0.0)  # the initial state is published on reset
    for k in range(1, 4):
        assert step(client).startswith(f"step {k}")
    msg = cloud_at(points, 3 * DT)
    np.testing.assert_allclose(xyz(msg), reference_positions(scene_file, 3), atol=1e-6)
    # paused: nothing advances
    n = len(points.messages)
    time.sleep(0.3)
    assert all(abs(t_of(m.header.stamp) - 3 * DT) < 1e-6 for m in points.messages[n:])
    pause(client, False)
    points.wait(lambda m: t_of(m[-1].header.stamp) > 10 * DT, 10)


def test_a_late_joiner_while_paused_gets_the_cloud(client, points, scene_file):
    """A subscriber that joins while the simulation is paused receives the paused state's cloud
    within 3 s (it is published again about once a second); the markers are offered
    transient local, so a late RViz gets the recent ones."""
    from rclpy.qos import DurabilityPolicy
    (info,) = client.node.get_publishers_info_by_topic("/fracture_markers")
    assert info.qos_profile.durability == DurabilityPolicy.TRANSIENT_LOCAL
    (info,) = client.node.get_publishers_info_by_topic("/points")
    assert info.qos_profile.durability == DurabilityPolicy.VOLATILE  # (output.points_latched: false)
    pause(client, True)
    try:
        time.sleep(1.5)
        paused_at = t_of(points.wait(lambda m: len(m) > 0, 10)[-1].header.stamp)
        late = client.listen(PointCloud2, "points")
        msgs = late.wait(lambda m: len(m) > 0, 3.0)
        assert abs(t_of(msgs[-1].header.stamp) - paused_at) < 1e-9  # the paused state
    finally:
        pause(client, False)


def test_step_refused_while_running(client):
    r = client.call(Trigger, f"{NODE}/step")
    assert not r.success and "pause" in r.message


# -- parameters ------------------------------------------------------------------------------------
def test_parameters_refused_with_reason(client):
    results = client.set_parameters(NODE, {
        "material.stiffness": 5.0,          # above the ROS range
        "material.yield": -1.0,             # below the minimum (no ROS range: inf upper bound)
        "solver.dt": math.nan,
        "solver.device": "tpu",
        "solver.seed": 3,                   # read-only
        "solver.gravity": [0.0, 1.0],
        "material.damping": 1,              # integer for a double
    })
    assert not any(r.successful for r in results)
    reasons = [r.reason for r in results]
    assert "stiffness" in reasons[0] and "2.0" in reasons[0]
    assert "below the minimum" in reasons[1]
    assert "NaN" in reasons[2] or "nan" in reasons[2].lower()
    assert "tpu" in reasons[3]
    assert "read-only" in reasons[4]
    assert "3 numbers" in reasons[5]
    assert "type" in reasons[6].lower()
    values = client.get_parameters(NODE, ["material.stiffness", "material.yield", "solver.dt"])
    assert values["material.stiffness"] == 1.0 and values["solver.dt"] == pytest.approx(DT)


def test_parameter_change_takes_effect_at_next_step(client, points):
    (r,) = client.set_parameters(NODE, {"solver.dt": 0.01})
    assert r.successful, r.reason
    try:
        pause(client, True)
        t0 = t_of(points.latest().header.stamp)
        step(client)
        cloud_at(points, t0 + 0.01)
    finally:
        client.set_parameters(NODE, {"solver.dt": DT})
        pause(client, False)


def test_unavailable_cuda_device_refused(client):
    import warp as wp
    wp.init()
    if wp.get_cuda_device_count() > 0:
        pytest.skip("CUDA present")
    (r,) = client.set_parameters(NODE, {"solver.device": "cuda:0"})
    assert not r.successful and "not available" in r.reason


def _switch_keeps_the_state(client, points, scene_file, name, value, restore, atol):
    """After one step, set parameter `name` to `value`, two more steps: the node publishes the
    state an uninterrupted run reaches (to `atol` m); `restore` set back afterwards."""
    pause(client, True)
    try:
        reset(client)
        step(client)
        (r,) = client.set_parameters(NODE, {name: value})
        assert r.successful, r.reason
        step(client)
        step(client)
        np.testing.assert_allclose(xyz(cloud_at(points, 3 * DT)), reference_positions(scene_file, 3), atol=atol)
        assert client.get_parameters(NODE, [name])[name] == value
    finally:
        client.set_parameters(NODE, {name: restore})
        pause(client, False)


def test_device_switch_keeps_the_state(client, points, scene_file):
    """`solver.device` set to the device it runs on (cpu here) changes nothing: the state goes
    on exactly (the cpu <-> cuda migration is the next test, on a GPU machine)."""
    _switch_keeps_the_state(client, points, scene_file, "solver.device", "cpu", "cpu", 1e-6)


def test_precision_switch_keeps_the_state(client, points, scene_file):
    """`solver.precision` float64 mid-run: the node goes on from the same state in double and
    publishes the same motion (to float32 round-off); back to float32 afterwards."""
    _switch_keeps_the_state(client, points, scene_file, "solver.precision", "float64", "float32", 1e-5)


def test_device_switch_cpu_cuda_keeps_the_state(client, points, scene_file):
    """cpu -> cuda:0 -> cpu mid-run: positions continue from where the old device stopped."""
    import warp as wp
    wp.init()
    if wp.get_cuda_device_count() == 0:
        pytest.skip("needs a CUDA device (run on the GPU machine)")
    pause(client, True)
    try:
        reset(client)
        step(client)
        for dev in ("cuda:0", "cpu"):
            (r,) = client.set_parameters(NODE, {"solver.device": dev})
            assert r.successful, r.reason
            step(client)
        np.testing.assert_allclose(xyz(cloud_at(points, 3 * DT)), reference_positions(scene_file, 3), atol=1e-4)
        deadline = time.monotonic() + 10
        while client.get_parameters(NODE, ["solver.device"])["solver.device"] != "cpu":
            assert time.monotonic() < deadline
            time.sleep(0.1)
    finally:
        pause(client, False)


def test_setting_the_running_scene_changes_nothing(client, points, scene_file):
    """`scene` set to the value it has (e.g. by a parameter load) does not reload: the
    simulated time goes on."""
    before = t_of(points.wait(lambda m: len(m) >= 2, 20)[-1].header.stamp)
    points.clear()
    (r,) = client.set_parameters(NODE, {"scene": str(scene_file)})
    assert r.successful, r.reason
    after = [t_of(m.header.stamp) for m in points.wait(lambda m: len(m) >= 60, 30)]
    assert min(after) > before, (before, min(after))  # no restart from t = 0


def test_clock_publisher_exists_only_while_enabled(client, points):
    def publishers():
        return len(client.node.get_publishers_info_by_topic("/clock"))

    def wait_for(n):
        deadline = time.monotonic() + 15
        while publishers() != n:
            assert time.monotonic() < deadline, f"/clock publishers: {publishers()} (want {n})"
            time.sleep(0.1)

    wait_for(1)
    (r,) = client.set_parameters(NODE, {"output.publish_clock": False})
    assert r.successful, r.reason
    try:
        wait_for(0)
    finally:
        (r,) = client.set_parameters(NODE, {"output.publish_clock": True})
        assert r.successful, r.reason
    wait_for(1)


def test_scene_reload(client, points, tmp_path, scene_file):
    """A new scene brings its own settings; what the user set is kept; a bad scene is refused."""
    other = write_tiny_scene(tmp_path / "other.yaml", size=(0.6, 0.2, 0.2), params={"material.damping": 0.25})
    from csm_ros.scenes import load_scene
    n_other = load_scene(str(other)).particle_count
    (bad,) = client.set_parameters(NODE, {"scene": str(tmp_path / "missing.yaml")})
    assert not bad.successful and "missing.yaml" in bad.reason
    (r,) = client.set_parameters(NODE, {"impulse.radius": 0.2})
    assert r.successful, r.reason
    (r,) = client.set_parameters(NODE, {"scene": str(other)})
    assert r.successful, r.reason
    try:
        points.wait(lambda m: m[-1].width == n_other, 60)
        deadline = time.monotonic() + 10
        while client.get_parameters(NODE, ["material.damping"])["material.damping"] != 0.25:
            assert time.monotonic() < deadline, "the new scene's material.damping was not mirrored"
            time.sleep(0.1)
        assert client.get_parameters(NODE, ["impulse.radius"])["impulse.radius"] == 0.2
    finally:
        (r,) = client.set_parameters(NODE, {"scene": str(scene_file)})
        assert r.successful, r.reason
    points.wait(lambda m: m[-1].width == load_scene(str(scene_file)).particle_count, 60)
    deadline = time.monotonic() + 10
    while client.get_parameters(NODE, ["material.damping"])["material.damping"] != 0.0:
        assert time.monotonic() < deadline, "material.damping did not return to the default"
        time.sleep(0.1)


def test_scene_set_back_while_loading_is_not_lost(client, points, tmp_path, scene_file):
    """`scene` set to another scene and, while that one loads, back: the node ends up running
    the scene the parameter names (the set back used to be taken for "no change")."""
    from csm_ros.scenes import load_scene
    big = write_tiny_scene(tmp_path / "big.yaml", size=(3.2, 1.2, 1.2))  # ~37k particles: ~1 s to load
    n_first = load_scene(str(scene_file)).particle_count
    (r,) = client.set_parameters(NODE, {"scene": str(big)})
    assert r.successful, r.reason
    time.sleep(0.2)  # the simulation thread has taken the reload (a step takes milliseconds)
    (r,) = client.set_parameters(NODE, {"scene": str(scene_file)})
    assert r.successful, r.reason
    assert client.get_parameters(NODE, ["scene"])["scene"] == str(scene_file)
    points.clear()
    msgs = points.wait(lambda m: len(m) >= 1 and m[-1].width == n_first, 60)
    time.sleep(1.0)  # nothing else queued: the first scene stays
    assert points.messages[-1].width == n_first and msgs
    assert client.get_parameters(NODE, ["scene"])["scene"] == str(scene_file)


# -- commands ----------------------------------------------------------------------------------------
def odom(pos=(0.0, 0.0, 0.0), lin=(0.0, 0.0, 0.0), frame="world", child="", quat=(0.0, 0.0, 0.0, 1.0),
         radius=0.0) -> Odometry:
    m = Odometry()
    m.header.frame_id, m.child_frame_id = frame, child
    p, t = m.pose.pose, m.twist.twist
    p.position.x, p.position.y, p.position.z = pos
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = quat
    t.linear.x, t.linear.y, t.linear.z = lin
    cov = [0.0] * 36
    cov[0] = radius
    m.pose.covariance = cov
    return m


def test_bad_commands_rejected_and_counted(client, node, diagnostics, points):
    before = int(fresh_diag(diagnostics)["rejected_commands"])
    impulse = client.publisher(Odometry, "impulse")
    projectile = client.publisher(Odometry, "projectile")
    plane = client.publisher(Odometry, "plane")
    impulse.publish(odom(lin=(math.nan, 0.0, 0.0)))
    impulse.publish(odom(pos=(math.inf, 0.0, 0.0)))
    projectile.publish(odom(frame="map"))
    impulse.publish(odom(radius=-0.2))
    plane.publish(odom(child="no_such_plane", quat=(0.0, 0.0, 0.0, 0.0)))  # remove an unknown plane
    plane.publish(odom(child=""))
    interaction = client.publisher(String, "interaction")
    interaction.publish(String(data="{type: moving_plane, name: g, normal: [0, 0, 0], offset: 0.1}"))  # zero normal
    interaction.publish(String(data="not: [valid"))  # YAML error
    interaction.publish(String(data="{type: hammer, name: h}"))  # unknown type
    interaction.publish(String(data="{name: nothing_here, remove: true}"))  # unknown name
    d = diagnostics.wait(lambda m: int(diag_values(m[-1])["rejected_commands"]) >= before + 10, 10)[-1]
    assert int(diag_values(d)["rejected_commands"]) == before + 10
    assert node.wait_output("rejected", 5)
    assert "unknown frame 'map'" in node.output() or "unknown plane" in node.output()
    t = t_of(points.latest().header.stamp)
    points.wait(lambda m: t_of(m[-1].header.stamp) > t + 0.1, 10)  # still running


def test_impulse_changes_the_motion(client, points, scene_file, diagnostics):
    pause(client, True)
    try:
        reset(client)
        before = int(fresh_diag(diagnostics)["commands_impulse_received"])
        client.publisher(Odometry, "impulse").publish(odom(lin=(0.0, 2.0, 0.0), radius=10.0))
        deadline = time.monotonic() + 10  # delivered (queued for the step) before the step
        while int(fresh_diag(diagnostics)["commands_impulse_received"]) == before:
            assert time.monotonic() < deadline, "the impulse never reached the node"
        step(client)
        moved = xyz(cloud_at(points, DT))
        plain = reference_positions(scene_file, 1)
        np.testing.assert_allclose(moved[:, 1] - plain[:, 1], 2.0 * DT, atol=0.2 * 2.0 * DT)
    finally:
        pause(client, False)


def test_impulse_fractures_the_bar(client, points):
    """Pulling one half of the brittle bar away tears it: events, discs and new fragments."""
    events = client.listen(PointCloud2, "fracture_events")
    markers = client.listen(MarkerArray, "fracture_markers")
    pause(client, True)
    try:
        reset(client)
        client.publisher(Odometry, "impulse").publish(odom(pos=(0.5, 0.0, 0.0), lin=(5.0, 0.0, 0.0), radius=0.45))
        time.sleep(0.3)
    finally:
        pause(client, False)
    msgs = events.wait(timeout=30)
    ev = cloud_to_array(msgs[0])
    assert msgs[0].header.frame_id == "world" and t_of(msgs[0].header.stamp) > 0
    assert len(ev) >= 1 and {"nx", "ny", "nz", "cluster", "new_cluster", "stretch"} <= set(ev.dtype.names)
    assert np.all(ev["stretch"] > 1.0)
    np.testing.assert_allclose(np.sqrt(ev["nx"] ** 2 + ev["ny"] ** 2 + ev["nz"] ** 2), 1.0, atol=1e-4)
    assert abs(ev["nx"][0]) > 0.7  # pulled along x: the crack plane faces x
    markers.wait(lambda m: any(x.ns == "fractures" for a in m for x in a.markers), 10)
    cloud = points.wait(lambda m: len(np.unique(cloud_to_array(m[-1])["fragment"])) > 1, 10)[-1]
    assert cloud.width >= len(ev)


# -- the snapshot tool ---------------------------------------------------------------------------------
def test_snapshot_writes_png(node, tmp_path):
    out = tmp_path / "snap.png"
    snap = NodeProcess([sys.executable, "-m", "csm_ros.ros.snapshot", "-o", str(out),
                        "--skip", "2", "--timeout", "30"])
    try:
        snap.proc.wait(60)
    finally:
        snap.kill()
    assert snap.proc.returncode == 0, snap.output()
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# -- last: the examples include a projectile -------------------------------------------------------
def test_msg_examples_are_accepted(client, diagnostics, points):
    markers = client.listen(MarkerArray, "fracture_markers")
    before = int(fresh_diag(diagnostics)["rejected_commands"])
    for topic in ("impulse", "projectile", "plane"):
        msg = set_message_fields(Odometry(), yaml.safe_load((REPO / "msg_examples" / f"{topic}.yaml").read_text()))
        client.publisher(Odometry, topic).publish(msg)
    msg = set_message_fields(String(), yaml.safe_load((REPO / "msg_examples" / "interaction.yaml").read_text()))
    client.publisher(String, "interaction").publish(msg)
    markers.wait(lambda m: any(x.ns == "planes" and x.text == "twist" for a in m for x in a.markers), 10)
    markers.wait(lambda m: any(x.ns == "planes" and x.text == "floor" for a in m for x in a.markers), 10)
    markers.wait(lambda m: any(x.ns == "projectiles" for a in m for x in a.markers), 10)
    assert int(fresh_diag(diagnostics)["rejected_commands"]) == before
    # remove the example plane again: its marker is deleted
    client.publisher(Odometry, "plane").publish(odom(child="floor", quat=(0.0, 0.0, 0.0, 0.0)))
    markers.wait(lambda m: any(x.ns == "planes" and x.action == Marker.DELETE for a in m for x in a.markers), 10)
    client.publisher(String, "interaction").publish(String(data="{name: twist, remove: true}"))
    markers.wait(lambda m: not any(x.ns == "planes" and x.text == "twist" and x.action == Marker.ADD
                                   for x in m[-1].markers), 10)
    assert int(fresh_diag(diagnostics)["rejected_commands"]) == before
