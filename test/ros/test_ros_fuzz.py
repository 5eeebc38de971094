"""Node-level fuzzing: the real `csm_node` (subprocess, tiny scene) under a burst of random,
mostly bad commands on impulse / projectile / plane and random parameter sets.

Property: the node stays alive, keeps publishing `points` with finite positions, answers every
parameter set (accepted, or refused with a reason), and its diagnostics count at least the
commands that command validation refuses.
"""

from __future__ import annotations

import math
import random
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from hypothesis import Phase, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry
from sensor_msgs.msg import PointCloud2

from csm_ros.ros.commands import (CommandError, impulse_from_odometry, plane_from_odometry,
                                  projectile_from_odometry)
from csm_ros.ros.pointcloud import cloud_to_array
from csm_ros.spec.params import PARAM_SPECS
from ros_testing import Client, process_alive, running_node
from scene_files import write_tiny_scene

NODE = "/csm_node"
BURST = 50
NASTY = [0.0, -0.0, 1.0, -1.0, 0.5, math.nan, math.inf, -math.inf, 1e308, -1e308, 1e-320, 1e200, 3.0]
FRAMES = ["", "world", "/world", "map", "wörld", " ", "base_link"]
NAMES = ["", " ", "floor", "fuzz_plane", "\u5e73\u9762", "x" * 100]
#: Parameters the fuzzer leaves alone: the scene (a reload), the frame (it changes which
#: commands are valid) and read-only ones.
SKIP = {"scene", "output.frame_id"}


def _float(rng: random.Random) -> float:
    return rng.choice(NASTY) if rng.random() < 0.6 else rng.uniform(-2.0, 2.0)


def random_odometry(rng: random.Random) -> Odometry:
    m = Odometry()
    m.header.frame_id = rng.choice(FRAMES)
    m.child_frame_id = rng.choice(NAMES)
    p, t = m.pose.pose, m.twist.twist
    p.position.x, p.position.y, p.position.z = (_float(rng) for _ in range(3))
    q = rng.choice([(0.0, 0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), tuple(_float(rng) for _ in range(4))])
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = q
    t.linear.x, t.linear.y, t.linear.z = (_float(rng) for _ in range(3))
    t.angular.x, t.angular.y, t.angular.z = (_float(rng) for _ in range(3))
    cov = list(m.pose.covariance)
    cov[0] = rng.choice([0.0, 0.0, -1.0, 0.05, math.nan, math.inf, 1e308])
    m.pose.covariance = cov
    return m


def refused_locally(topic: str, msg: Odometry) -> bool:
    """Whether command validation refuses `msg` (with the node's default parameters)."""
    try:
        if topic == "impulse":
            impulse_from_odometry(msg, frame_id="world", radius=0.1)
        elif topic == "projectile":
            projectile_from_odometry(msg, frame_id="world", radius=0.1, momentum_scale=0.0)
        else:
            plane_from_odometry(msg, frame_id="world")
    except CommandError:
        return True
    return False


def random_value(rng: random.Random, spec):
    """A value of a random type: mostly the wrong type or out of range, sometimes valid."""
    kind = rng.choice(["same", "same", "bool", "int", "float", "str", "list"])
    if kind == "same":
        kind = {"vec3": "list"}.get(spec.kind, spec.kind)
    if kind == "bool":
        return rng.random() < 0.5
    if kind == "int":
        lo = int(spec.low) if spec.low is not None and math.isfinite(spec.low) else -10
        hi = int(spec.high) if spec.high is not None and math.isfinite(spec.high) else 10
        return rng.choice([lo, hi, lo - 1, hi + 1, rng.randint(min(lo, hi), max(lo, hi)), -(2**40)])
    if kind == "float":
        lo = spec.low if spec.low is not None else -10.0
        hi = spec.high if spec.high is not None and math.isfinite(spec.high) else lo + 10.0
        return rng.choice([math.nan, math.inf, -math.inf, lo, hi, lo - 1.0, hi + 1.0, rng.uniform(lo, hi)])
    if kind == "str":
        return rng.choice(["", "cpu", "cuda:7", "gpu", "auto", "\u00e9", "1.0"])
    n = rng.choice([2, 3, 3, 4])
    return [rng.choice([0.0, -9.81, 1e6, math.nan, rng.uniform(-10, 10)]) for _ in range(n)]


@pytest.fixture(scope="module")
def node(tmp_path_factory):
    scene = write_tiny_scene(tmp_path_factory.mktemp("fuzz") / "tiny.yaml")
    yield from running_node("-p", f"scene:={scene}", "-p", "solver.device:=cpu")


@pytest.fixture(scope="module")
def client(node):
    c = Client("csm_fuzz_client")
    yield c
    c.close()


def _rejected(diagnostics) -> int:
    msg = diagnostics.messages[-1]
    (status,) = [s for s in msg.status if s.name.startswith(NODE + ":")]
    return int({kv.key: kv.value for kv in status.values}["rejected_commands"])


def _fresh_rejected(diagnostics, timeout: float = 10.0) -> int:
    n = len(diagnostics.messages)
    diagnostics.wait(lambda m: len(m) > n, timeout)
    return _rejected(diagnostics)


@settings(max_examples=3, deadline=None, phases=[Phase.explicit, Phase.reuse, Phase.generate])
@given(seed=st.integers(0, 2**32 - 1))
def test_node_survives_command_and_parameter_fuzz(node, client, seed):
    rng = random.Random(seed)
    points = client.listen(PointCloud2, "points")
    diagnostics = client.listen(DiagnosticArray, "/diagnostics")
    pubs = {topic: client.publisher(Odometry, topic) for topic in ("impulse", "projectile", "plane")}
    before = _fresh_rejected(diagnostics, 15)

    expected_refusals = 0
    for _ in range(BURST):
        topic = rng.choice(list(pubs))
        msg = random_odometry(rng)
        expected_refusals += refused_locally(topic, msg)
        pubs[topic].publish(msg)
        time.sleep(0.01)  # the command subscriptions keep 10 messages

    specs = [s for s in PARAM_SPECS if s.name not in SKIP and not s.read_only]
    touched = sorted({s.name for s in rng.sample(specs, 6)})
    original = client.get_parameters(NODE, touched)
    try:
        for _ in range(3):
            values = {name: random_value(rng, next(s for s in specs if s.name == name)) for name in touched}
            for name, value in values.items():
                (result,) = client.set_parameters(NODE, {name: value})
                assert result.successful or result.reason, (name, value)
    finally:
        results = client.set_parameters(NODE, original)
        assert all(r.successful for r in results), [r.reason for r in results]

    deadline = time.monotonic() + 20
    while _rejected(diagnostics) < before + expected_refusals and time.monotonic() < deadline:
        _fresh_rejected(diagnostics)
    rejected = _rejected(diagnostics) - before
    assert expected_refusals <= rejected <= BURST, (expected_refusals, rejected, node.output()[-2000:])

    assert process_alive(node.pid), node.output()[-3000:]
    points.clear()
    cloud = points.wait(lambda m: len(m) >= 3, 30)[-1]  # still publishing
    a = cloud_to_array(cloud)
    xyz = np.stack([a["x"], a["y"], a["z"]], -1)
    assert len(xyz) > 0 and np.all(np.isfinite(xyz)), "non-finite positions after the fuzz"
