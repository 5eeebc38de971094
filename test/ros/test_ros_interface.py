"""The node's interface details (issues 15 and 16), on the real `csm_node` in a subprocess:
parameter dump/load round trip, /clock before the cloud, QoS parameters, per-topic command
counts, the command queue, reset and pause semantics, and Warp's output.

The node publishes `points` best-effort here (`output.points_reliability:=best_effort`), so the
cloud listeners of this module are best-effort too.
"""

from __future__ import annotations

import importlib.util
import math
import re
import signal
import threading
import time

import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.srv import ListParameters
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import SetBool, Trigger

from ros_testing import Client, NodeProcess, node_command, running_node
from scene_files import write_tiny_scene
from test_ros_node import diag_values, fresh_diag, odom, t_of

NODE = "/csm_node"
BEST_EFFORT = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)


@pytest.fixture(scope="module")
def node(tmp_path_factory):
    scene = write_tiny_scene(tmp_path_factory.mktemp("scenes") / "tiny.yaml")
    yield from running_node("-p", f"scene:={scene}", "-p", "solver.device:=cpu",
                            "-p", "output.points_reliability:=best_effort")


@pytest.fixture(scope="module")
def client(node):
    c = Client("csm_interface_client")
    yield c
    c.close()


@pytest.fixture(scope="module")
def diagnostics(client):
    return client.listen(DiagnosticArray, "/diagnostics")


@pytest.fixture(scope="module")
def points(client):
    return client.listen(PointCloud2, "points", BEST_EFFORT)


def call_pause(client, on: bool) -> str:
    r = client.call(SetBool, f"{NODE}/pause", SetBool.Request(data=on))
    assert r.success, r.message
    return r.message


# -- Warp's output -----------------------------------------------------------------------------------
def test_no_raw_warp_output(node, points):
    points.wait(lambda m: len(m) >= 5, 30)  # the kernels have loaded by now
    out = node.output()
    raw = [line for line in out.splitlines()
           if re.match(r"Module \S+ .*load on device", line) or re.match(r"Warp \S+ initialized", line)]
    assert not raw, raw[:5]
    if importlib.util.find_spec("tf2_ros") is None:  # the pip path: said once, at start-up
        assert out.count("tf2_ros is not importable") == 1


# -- parameters ----------------------------------------------------------------------------------------
def dump_parameters(client, node_name: str) -> str:
    """The text `ros2 param dump` writes: ``{node: {ros__parameters: {nested by dots}}}`` through
    ``yaml.dump(default_flow_style=False)``."""
    names = client.call(ListParameters, f"{node_name}/list_parameters").result.names
    values = client.get_parameters(node_name, list(names))
    tree: dict = {}
    for name in sorted(names):
        *groups, leaf = name.split(".")
        level = tree
        for g in groups:
            level = level.setdefault(g, {})
        value = values[name]
        level[leaf] = list(value) if not isinstance(value, (str, bool, int, float)) else value  # arrays as lists
    return yaml.dump({node_name: {"ros__parameters": tree}}, default_flow_style=False)


def test_parameter_dump_then_load_changes_nothing(client, node, diagnostics, tmp_path):
    """A runtime dump loaded back the way `ros2 param load` does (rclpy's
    `load_parameter_file`: YAML, then ``str`` and a YAML type guess per value) succeeds for every
    writable parameter, leaves the values as they are, and neither migrates nor recaptures."""
    text = dump_parameters(client, NODE)
    assert "toughness_falloff: .inf" in text
    path = tmp_path / "dump.yaml"
    path.write_text(text)
    before = fresh_diag(diagnostics)
    pc = client.parameters(NODE)
    from ros_testing import wait_future
    results = wait_future(pc.load_parameter_file(str(path)), 30).results
    from rclpy.parameter import parameter_dict_from_yaml_file
    names = list(parameter_dict_from_yaml_file(str(path)))
    from csm_ros.spec.params import PARAM_SPECS
    read_only = {s.name for s in PARAM_SPECS if s.read_only} | {"start_type_description_service"}
    assert {"solver.seed", "output.points_depth", "camera.qos"} <= read_only
    failed = {n: r.reason for n, r in zip(names, results) if not r.successful}
    assert set(failed) <= read_only, failed
    assert all("read-only" in reason for reason in failed.values()), failed
    assert client.get_parameters(NODE, ["fracture.toughness_falloff"])["fracture.toughness_falloff"] == math.inf
    after = diagnostics.wait(lambda m: int(diag_values(m[-1])["step"]) > int(before["step"]) + 60, 20)[-1]
    after = diag_values(after)
    assert after["graph_captures"] == before["graph_captures"], (before["graph_captures"], after["graph_captures"])
    assert float(after["sim_time_s"]) > float(before["sim_time_s"])
    assert "migrated" not in node.output()


def test_each_current_value_changes_nothing(client, node, diagnostics):
    """dt, device, stiffness, gravity and realtime factor set to what they are: no recapture; a
    new stiffness (a live parameter) neither; a new iteration count (structural) recaptures."""
    names = ["solver.dt", "solver.device", "material.stiffness", "solver.gravity", "solver.realtime_factor"]
    current = client.get_parameters(NODE, names)
    before = fresh_diag(diagnostics)
    for name in names:
        (r,) = client.set_parameters(NODE, {name: current[name]})
        assert r.successful, (name, r.reason)
    after = diag_values(diagnostics.wait(lambda m: int(diag_values(m[-1])["step"]) > int(before["step"]) + 60, 20)[-1])
    assert after["graph_captures"] == before["graph_captures"]
    assert "migrated" not in node.output()
    # a new stiffness goes into the device rows (no capture); a new iteration count is captured anew
    (r,) = client.set_parameters(NODE, {"material.stiffness": current["material.stiffness"] * 0.5})
    assert r.successful, r.reason
    iterations = client.get_parameters(NODE, ["solver.constraint_iterations"])["solver.constraint_iterations"]
    try:
        live = diag_values(diagnostics.wait(
            lambda m: int(diag_values(m[-1])["step"]) > int(after["step"]) + 60, 20)[-1])
        assert live["graph_captures"] == after["graph_captures"]
        (r,) = client.set_parameters(NODE, {"solver.constraint_iterations": iterations + 1})
        assert r.successful, r.reason
        diagnostics.wait(lambda m: int(diag_values(m[-1])["graph_captures"]) > int(live["graph_captures"]), 20)
    finally:
        client.set_parameters(NODE, {"material.stiffness": current["material.stiffness"],
                                     "solver.constraint_iterations": iterations})


def test_a_dump_loads_back_at_start_up(client, node, tmp_path):
    """A dump given to a new node with ``--params-file`` (rcl's YAML parser, then the node's
    start-up checks) loads every value back: the dump itself (``.inf``, strings, integers) and,
    edited into it, a quaternion (``camera.orientation``) and 3-vectors that are not the defaults.
    The copy runs in its own namespace with /diagnostics and /clock remapped (no crosstalk)."""
    tree = yaml.safe_load(dump_parameters(client, NODE))[NODE]["ros__parameters"]
    edits = {("camera", "orientation"): [0.0, 0.7071067811865476, 0.0, 0.7071067811865476],
             ("camera", "position"): [0.25, 1.5, -2.0], ("output", "frame_rotation"): [0.1, 0.0, -0.2],
             ("solver", "gravity"): [0.0, -9.0, 0.5], ("output", "points_fields"): "xyz_fragment"}
    for (group, leaf), value in edits.items():
        assert tree[group][leaf] != value  # a change the copy must show
        tree[group][leaf] = value
    copy = "/copy/csm_copy"
    path = tmp_path / "dump.yaml"
    path.write_text(yaml.dump({copy: {"ros__parameters": tree}}, default_flow_style=False))
    proc = NodeProcess(node_command("-r", "__node:=csm_copy", "-r", "__ns:=/copy", "--params-file", str(path),
                                    "-r", "/diagnostics:=/copy/diagnostics", "-r", "/clock:=/copy/clock"))
    try:
        assert proc.wait_output("particles", 120), proc.output()
        loaded = yaml.safe_load(dump_parameters(client, copy))[copy]["ros__parameters"]
    finally:
        try:
            rc = proc.stop(signal.SIGTERM)
        finally:
            proc.kill()
    assert rc == 0, proc.output()[-3000:]
    want, got = _flat(tree), _flat(loaded)
    differ = {n: (v, got.get(n)) for n, v in want.items() if got.get(n) != v}
    assert not differ and got.keys() == want.keys(), (differ, got.keys() ^ want.keys())


def _flat(tree: dict, prefix: str = "") -> dict:
    """``{a: {b: v}}`` -> ``{"a.b": v}`` (a dump's nesting back to parameter names)."""
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


# -- /clock before the cloud ---------------------------------------------------------------------------
def test_clock_published_before_its_cloud(client, node):
    """Every cloud's /clock (same stamp) is published before the cloud (DDS source timestamps)
    and seen first by a subscriber whose /clock subscription is older than its cloud
    subscription. A subscriber with the opposite order may see the pair the other way round when
    both wait at once (rclpy's executor takes ready subscriptions in creation order): the node
    publishes /clock before the step runs to make that rare; it is measured, not asserted."""
    got = {"points_first": [], "clock": [], "clock_first": []}
    lock = threading.Lock()
    seen = iter(range(10**9))

    def keep(kind, stamp_of):
        def cb(msg, info):
            with lock:
                got[kind].append((round(t_of(stamp_of(msg)), 6), info["source_timestamp"], next(seen)))
        return cb
    cloud = lambda m: m.header.stamp  # noqa: E731
    subs = [client.node.create_subscription(PointCloud2, "points", keep("points_first", cloud), BEST_EFFORT),
            client.node.create_subscription(Clock, "/clock", keep("clock", lambda m: m.clock), 100),
            client.node.create_subscription(PointCloud2, "points", keep("clock_first", cloud), BEST_EFFORT)]
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with lock:
                if min(len(got["points_first"]), len(got["clock_first"])) >= 150:
                    break
            time.sleep(0.1)
    finally:
        for s in subs:
            client.node.destroy_subscription(s)
    with lock:
        clocks = {t: (src, order) for t, src, order in got["clock"]}
        first_clock = got["clock"][0][2]
        runs = {k: [c for c in got[k] if c[2] > first_clock] for k in ("points_first", "clock_first")}
    for kind, clouds in runs.items():
        assert len(clouds) >= 100, kind
        missing = [t for t, _, _ in clouds if t not in clocks]
        assert not missing, f"{kind}: {len(missing)} clouds without their /clock, e.g. {missing[:3]}"
        published_first = [t for t, src, _ in clouds if clocks[t][0] > src]
        assert not published_first, f"{len(published_first)} of {len(clouds)} clouds published before their /clock"
    seen_first = {k: sum(clocks[t][1] > order for t, _, order in clouds) for k, clouds in runs.items()}
    print(f"clouds seen before their /clock: {seen_first['clock_first']} of {len(runs['clock_first'])} "
          f"(clock subscription first), {seen_first['points_first']} of {len(runs['points_first'])} "
          "(cloud subscription first)")
    assert seen_first["clock_first"] == 0


# -- QoS -----------------------------------------------------------------------------------------------
def test_best_effort_points(client, points):
    """`output.points_reliability:=best_effort`: a best-effort subscriber gets clouds, a
    reliable one does not match the publisher."""
    (info,) = client.node.get_publishers_info_by_topic("/points")
    assert info.qos_profile.reliability == ReliabilityPolicy.BEST_EFFORT
    points.wait(lambda m: len(m) >= 5, 20)
    reliable = client.listen(PointCloud2, "points")
    time.sleep(2.0)
    assert not reliable.messages
    client.node.destroy_subscription(reliable.sub)


# -- commands ------------------------------------------------------------------------------------------
def test_commands_counted_per_topic(client, node, diagnostics):
    before = fresh_diag(diagnostics)
    impulse = client.publisher(Odometry, "impulse")
    plane = client.publisher(Odometry, "plane")
    for _ in range(3):
        impulse.publish(odom(lin=(0.0, 0.1, 0.0), radius=0.05))
    impulse.publish(odom(frame="map"))  # refused when parsed
    plane.publish(odom(child="no_such_plane", quat=(0.0, 0.0, 0.0, 0.0)))  # refused when applied
    plane.publish(odom(child="wall", pos=(0.0, -2.0, 0.0), quat=(-0.7071068, 0.0, 0.0, 0.7071068)))

    def counts(d):
        return {k: int(d[k]) for k in d if k.startswith("commands_")}
    want = counts(before)
    want["commands_impulse_accepted"] += 3
    want["commands_impulse_rejected"] += 1
    want["commands_plane_rejected"] += 1
    want["commands_plane_accepted"] += 1
    want["commands_impulse_received"] += 4
    want["commands_plane_received"] += 2
    msgs = diagnostics.wait(lambda m: counts(diag_values(m[-1])) == want, 15)
    d = diag_values(msgs[-1])
    assert int(d["interactions"]) == int(before["interactions"]) + 1
    assert int(d["rejected_commands"]) == int(before["rejected_commands"]) + 2
    out = node.output()
    assert "rejected a command on 'plane': " in out and "planeremoval" not in out
    plane.publish(odom(child="wall", quat=(0.0, 0.0, 0.0, 0.0)))  # remove it again
    diagnostics.wait(lambda m: int(diag_values(m[-1])["interactions"]) == int(before["interactions"]), 10)


def test_command_burst_is_kept(client, diagnostics):
    """100 impulses published at once all arrive (`commands.queue_depth` 100; the old 10 lost most)."""
    before = int(fresh_diag(diagnostics)["commands_impulse_accepted"])
    pub = client.publisher(Odometry, "impulse", QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                                                            reliability=ReliabilityPolicy.RELIABLE))
    msg = odom(lin=(0.0, 0.001, 0.0), radius=0.05)
    for _ in range(100):
        pub.publish(msg)
    deadline = time.monotonic() + 10
    got = before
    while time.monotonic() < deadline and got < before + 100:
        got = int(fresh_diag(diagnostics)["commands_impulse_accepted"])
    assert got == before + 100, f"{got - before} of 100 accepted"


def test_a_flood_is_counted_rate_limited_and_keeps_the_step_rate(client, diagnostics):
    """3000 projectiles published at once with a 200/s rate limit: every command the node
    received is accepted or rejected (most by the rate limit, the rest past projectile.max_count)
    and the simulation keeps stepping."""
    clock = client.listen(Clock, "/clock", QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                                                      reliability=ReliabilityPolicy.RELIABLE))
    (r,) = client.set_parameters(NODE, {"commands.max_rate": 200.0})
    assert r.successful, r.reason
    try:
        def rate(window=2.0):
            clock.clear()
            time.sleep(window)
            return len(clock.messages) / window
        before_rate = rate()
        before = fresh_diag(diagnostics)
        pub = client.publisher(Odometry, "projectile", QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5000,
                                                                   reliability=ReliabilityPolicy.RELIABLE))
        msg = odom(pos=(0.0, 3.0, 0.0), lin=(0.0, 1.0, 0.0), radius=0.01)  # flying away from the bar
        for _ in range(3000):
            pub.publish(msg)
        during = rate()
        # (a measurement, not a bound: the step rate depends on the machine; docs/NODE.md)
        print(f"steps/s before {before_rate:.1f}, in the 2 s after the flood {during:.1f}")
        assert during > 0  # the simulation kept stepping

        def delta(d, what):
            return int(d[f"commands_projectile_{what}"]) - int(before[f"commands_projectile_{what}"])
        msgs = diagnostics.wait(lambda m: delta(diag_values(m[-1]), "received") ==
                                delta(diag_values(m[-1]), "accepted") + delta(diag_values(m[-1]), "rejected")
                                and delta(diag_values(m[-1]), "received") > 100, 20)
        d = diag_values(msgs[-1])
        assert delta(d, "received") <= 3000 and delta(d, "rate_limited") > 0
        assert delta(d, "accepted") <= 100 + 200 * 10  # the burst, then the rate (at most ~10 s elapsed)
    finally:
        client.set_parameters(NODE, {"commands.max_rate": 1000.0})
        client.node.destroy_subscription(clock.sub)


# -- reset and pause -----------------------------------------------------------------------------------
def test_reset_zeroes_the_fracture_count(client, diagnostics):
    client.publisher(Odometry, "impulse").publish(odom(pos=(0.5, 0.0, 0.0), lin=(5.0, 0.0, 0.0), radius=0.45))
    diagnostics.wait(lambda m: int(diag_values(m[-1])["fractures_total"]) > 0, 20)
    r = client.call(Trigger, f"{NODE}/reset")
    assert r.success, r.message
    d = fresh_diag(diagnostics)  # two periods after the reset
    assert d["fractures_total"] == "0" and d["fragments"] == "1"
    assert float(d["sim_time_s"]) < 3.0


def test_scene_change_zeroes_the_fracture_count(client, diagnostics, tmp_path):
    client.publisher(Odometry, "impulse").publish(odom(pos=(0.5, 0.0, 0.0), lin=(5.0, 0.0, 0.0), radius=0.45))
    diagnostics.wait(lambda m: int(diag_values(m[-1])["fractures_total"]) > 0, 20)
    first = client.get_parameters(NODE, ["scene"])["scene"]
    other = write_tiny_scene(tmp_path / "other.yaml", size=(0.6, 0.2, 0.2))
    (r,) = client.set_parameters(NODE, {"scene": str(other)})
    assert r.successful, r.reason
    try:
        d = diagnostics.wait(lambda m: diag_values(m[-1])["scene"] == "other", 30)[-1]
        assert diag_values(d)["fractures_total"] == "0"
    finally:
        (r,) = client.set_parameters(NODE, {"scene": first})
        assert r.successful, r.reason
        diagnostics.wait(lambda m: diag_values(m[-1])["scene"] == "tiny", 30)


def test_status_line_interval(client, node):
    def status_lines():
        return len(re.findall(r"\]: t=[0-9.]+ s  steps/s=", node.output()))
    (r,) = client.set_parameters(NODE, {"output.status_interval": 0.0})
    assert r.successful, r.reason
    try:
        time.sleep(1.5)
        quiet = status_lines()
        time.sleep(3.0)
        assert status_lines() == quiet  # none while 0
        (r,) = client.set_parameters(NODE, {"output.status_interval": 1.0})
        assert r.successful, r.reason
        time.sleep(3.5)
        assert status_lines() >= quiet + 2
    finally:
        client.set_parameters(NODE, {"output.status_interval": 1.0})


def test_pause_answers_after_the_step_in_flight(client, diagnostics):
    """Running as fast as possible (a step is nearly always in flight): once pause has
    answered, simulated time stands at the time the answer gives."""
    clock = client.listen(Clock, "/clock", QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1000,
                                                      reliability=ReliabilityPolicy.RELIABLE))
    (r,) = client.set_parameters(NODE, {"solver.realtime_factor": 0.0})
    assert r.successful, r.reason
    try:
        for attempt in range(5):
            clock.wait(lambda m: len(m) > 20, 10)
            message = call_pause(client, True)
            t = float(re.search(r"t=([0-9.]+) s", message).group(1))
            time.sleep(0.3)  # every /clock of the paused state has arrived
            last = t_of(clock.messages[-1].clock)
            assert abs(last - t) < 1e-6, f"paused at t={t}, but /clock went on to {last}"
            if attempt == 0:
                d = fresh_diag(diagnostics)
                assert abs(float(d["sim_time_s"]) - t) < 1e-6 and d["paused"] == "True"
            clock.clear()
            call_pause(client, False)
    finally:
        client.set_parameters(NODE, {"solver.realtime_factor": 1.0})
        call_pause(client, False)
        client.node.destroy_subscription(clock.sub)


def test_diagnostics_keys_are_documented(diagnostics):
    from ros_testing import REPO
    text = (REPO / "docs" / "NODE.md").read_text()
    section = text[text.index("## Diagnostics"):]
    section = section[:section.index("\n## ", 3)]
    documented = set(re.findall(r"`([a-z_]+)`", section))
    topics = re.findall(r"`([a-z]+)`", section[section.index("commands_<topic>_rejected"):])[:4]
    documented |= {f"commands_{t}_{w}" for t in topics for w in ("accepted", "rejected", "rate_limited", "received")}
    values = fresh_diag(diagnostics)
    keys = set(values) - {"_level", "_message"}
    assert keys <= documented, keys - documented
    assert int(values["cpu_threads"]) == 1  # (the tiny scene, fewer than 2000 particles: one thread)
