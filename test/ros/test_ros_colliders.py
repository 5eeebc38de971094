"""Colliders on the node: the scripted gripper (`csm_gripper`, another process) publishes the
finger poses of the bundled `gripper` scene; the node publishes their wrenches, refuses bad
pose samples and counts them in /diagnostics; the `colliders` parameter adds colliders."""

from __future__ import annotations

import math
import sys
import time

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped, TwistStamped, WrenchStamped

from ros_testing import REPO, Client, NodeProcess, running_node

PROBE = ("[{name: probe, shape: sphere, dimensions: [0.05], position: [0.0, 2.0, 0.0], parent_frame: lab}, "
         "{name: wrist, shape: sphere, dimensions: [0.02], position: [0.0, 3.0, 0.0], pose_source: tf}]")


@pytest.fixture(scope="module")
def node():
    yield from running_node("-p", "scene:=gripper", "-p", "solver.device:=cpu", "-p", f"colliders:='{PROBE}'")


@pytest.fixture(scope="module")
def client(node):
    c = Client()
    yield c
    c.close()


@pytest.fixture(scope="module")
def wrenches(client):
    """Listeners of both fingers' wrenches, connected before the gripper starts its script."""
    out = {f: client.listen(WrenchStamped, f"{f}/wrench") for f in ("finger_left", "finger_right")}
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not all(len(x.messages) > 0 for x in out.values()):
        time.sleep(0.05)
    return out


@pytest.fixture(scope="module")
def gripper(node, wrenches):
    proc = NodeProcess([sys.executable, "-m", "csm_ros.demo.gripper"])
    try:
        assert proc.wait_output("gripper script", 60), proc.output()
        yield proc
    finally:
        try:
            proc.stop()
        finally:
            proc.kill()


def values(msg) -> dict:
    return {kv.key: kv.value for kv in msg.status[0].values}


def magnitude(w) -> float:
    f = w.wrench.force
    return math.sqrt(f.x * f.x + f.y * f.y + f.z * f.z)


def stamp(msg) -> float:
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


def test_gripper_script_is_an_entry_point():
    assert "csm_gripper = csm_ros.demo.gripper:main" in (REPO / "setup.py").read_text()


def test_the_scripted_gripper_squeezes_the_ball_and_the_wrench_shows_it(node, client, wrenches, gripper):
    left, right = wrenches["finger_left"], wrenches["finger_right"]
    client.listen(WrenchStamped, "probe/wrench").wait(timeout=30)  # the parameter's collider has topics too
    # the squeeze (script time 0.5 - 2.0 s): the ball pushes the fingers apart, left to +z
    msgs = left.wait(lambda m: any(w.wrench.force.z > 0.05 for w in m), timeout=60)
    assert all(w.header.frame_id == "finger_left" for w in msgs)
    times = [stamp(w) for w in msgs]
    assert times == sorted(times) and len(set(times)) == len(times)  # one per step, in simulation time
    r = right.wait(lambda m: any(w.wrench.force.z < -0.05 for w in m), timeout=30)
    assert r[-1].header.frame_id == "finger_right"
    # opened again: after the squeeze, a run of steps without contact

    def released(m):
        fz = np.array([w.wrench.force.z for w in m])
        first = int(np.argmax(fz > 0.05))
        free = np.abs(fz[first:]) == 0.0
        run = np.convolve(free, np.ones(10), "valid") if len(free) >= 10 else np.zeros(1)
        return fz.max() > 0.05 and run.max() == 10
    left.wait(released, timeout=60)


def test_diagnostics_count_colliders_and_refused_poses(node, client, gripper):
    diagnostics = client.listen(DiagnosticArray, "/diagnostics")
    d = values(diagnostics.wait(timeout=20)[-1])
    assert d["colliders"] == "4"
    accepted = int(d["collider_poses_accepted"])
    pub = client.publisher(PoseStamped, "probe/pose")
    bad = []
    for frame, xyz, q, sec in [("lab", (math.nan, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0),   # not finite
                               ("elbow", (0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0),      # unknown frame
                               ("lab", (0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 0.0), 0),        # no rotation
                               ("lab", (0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), 100000)]:  # far in the future
        msg = PoseStamped()
        msg.header.frame_id, msg.header.stamp.sec = frame, sec
        msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = xyz
        msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z, msg.pose.orientation.w = q
        bad.append(msg)
    for msg in bad:
        pub.publish(msg)
    ok = PoseStamped()
    ok.header.frame_id = "lab"
    ok.pose.position.y, ok.pose.orientation.w = 1.5, 1.0
    pub.publish(ok)
    old = PoseStamped()  # older than the accepted sample (stamped 1 ns)
    old.header.frame_id, old.header.stamp.nanosec = "lab", 1
    old.pose.orientation.w = 1.0
    pub.publish(old)
    twists = client.publisher(TwistStamped, "probe/twist")
    for frame, lin, sec in [("lab", (0.1, 0.0, 0.0), 0), ("lab", (math.nan, 0.0, 0.0), 0),
                            ("elbow", (0.0, 0.0, 0.0), 0), ("lab", (0.0, 0.0, 0.0), 100000)]:
        msg = TwistStamped()
        msg.header.frame_id, msg.header.stamp.sec = frame, sec
        msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = lin
        twists.publish(msg)

    def counted(m):
        v = values(m[-1])
        return (int(v["collider_poses_refused_not_finite"]) >= 1 and int(v["collider_poses_refused_unknown_frame"]) >= 1
                and int(v["collider_poses_refused_bad_orientation"]) >= 1 and int(v["collider_poses_refused_future"]) >= 1
                and int(v["collider_poses_refused_out_of_order"]) >= 1 and int(v["collider_twists_accepted"]) >= 1
                and int(v["collider_twists_refused_not_finite"]) >= 1
                and int(v["collider_twists_refused_unknown_frame"]) >= 1
                and int(v["collider_twists_refused_future"]) >= 1)
    d = values(diagnostics.wait(counted, timeout=20)[-1])
    assert int(d["collider_poses_refused"]) >= 5 and int(d["collider_twists_refused"]) >= 3
    assert int(d["collider_poses_accepted"]) > accepted  # the gripper's (and the valid probe pose)
    assert "finger_left:" in d["collider_contacts"] and "probe:" in d["collider_contacts"]
    for key in ("colliders_touching", "colliders_holding"):
        assert int(d[key]) >= 0


def test_collider_markers_move_with_the_fingers_and_csm_view_draws_them(node, client, gripper):
    from visualization_msgs.msg import MarkerArray

    from csm_ros.ros.colliders import NS_COLLIDERS
    from csm_ros.view.shapes import marker_actions

    markers = client.listen(MarkerArray, "fracture_markers")

    def left(msgs):
        return [m for a in msgs for m in a.markers if m.ns == NS_COLLIDERS and m.id == 0 and m.action == m.ADD]
    # the script moved finger_left from its declared z = 0.25 m to the bar (0.055 m)
    msgs = markers.wait(lambda m: any(abs(x.pose.position.z - 0.25) > 0.05 for x in left(m)), timeout=60)
    assert all(x.type == x.CUBE and x.header.frame_id == "world" for x in left(msgs))
    array = [a for a in msgs if any(m.ns == NS_COLLIDERS for m in a.markers)][-1]
    shapes, rejected = marker_actions(array)
    assert not rejected
    kinds = {s.key: s.kind for s in shapes if hasattr(s, "kind")}
    assert kinds[f"{NS_COLLIDERS}/0"] == "box" and kinds[f"{NS_COLLIDERS}/6"] == "sphere"  # finger, probe


def test_colliders_added_and_removed_with_markers(node, client, gripper):
    """colliders/add: a CUBE marker declares a collider (its topics appear, its wrench comes
    every step); a marker no collider can be made of is rejected and counted with the
    interaction commands; DELETE removes the collider."""
    from visualization_msgs.msg import Marker

    diagnostics = client.listen(DiagnosticArray, "/diagnostics")
    before = values(diagnostics.wait(timeout=20)[-1])
    pub = client.publisher(Marker, "colliders/add")
    cube = Marker(ns="block", type=Marker.CUBE, action=Marker.ADD, text="{friction: 0.2}")
    cube.header.frame_id = "world"
    cube.pose.position.y, cube.pose.orientation.w = 3.0, 1.0
    cube.scale.x = cube.scale.y = cube.scale.z = 0.1
    wrench = client.listen(WrenchStamped, "block/wrench")
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and not wrench.messages:
        pub.publish(cube)  # (until the subscription is matched)
        time.sleep(0.2)
    assert wrench.wait(timeout=10)[-1].header.frame_id == "block"
    pub.publish(Marker(ns="arrow", type=Marker.ARROW, action=Marker.ADD))
    rejected = int(before["commands_interaction_rejected"])
    d = values(diagnostics.wait(lambda m: values(m[-1])["colliders"] == "5" and
                                int(values(m[-1])["commands_interaction_rejected"]) > rejected, timeout=20)[-1])
    assert "not a collider shape" in d["last_rejection"]
    pub.publish(Marker(ns="block", action=Marker.DELETE))
    diagnostics.wait(lambda m: values(m[-1])["colliders"] == "4", timeout=20)


def test_a_tf_collider_is_looked_up_or_said_to_stay(node, client):
    """pose_source tf: the node's TF timer runs for it. On the pip path (no tf2_ros) it warns
    once and leaves the collider where it was declared; with tf2_ros, its frame (published by
    no one here) is unknown, and every lookup is counted as an unknown_frame refusal."""
    import importlib.util

    client.listen(WrenchStamped, "wrist/wrench").wait(timeout=30)  # (its topics exist like any collider's)
    if importlib.util.find_spec("tf2_ros") is None:
        assert node.wait_output("pose_source tf stay where they were declared", 20), node.output()[-2000:]
        time.sleep(0.5)  # (several timer periods)
        assert node.output().count("pose_source tf stay where they were declared") == 1
    else:
        diagnostics = client.listen(DiagnosticArray, "/diagnostics")
        diagnostics.wait(lambda m: int(values(m[-1])["collider_poses_refused_unknown_frame"]) > 5, timeout=20)
