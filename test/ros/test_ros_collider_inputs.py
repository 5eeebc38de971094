"""Collider inputs of the node besides ``<collider>/pose`` (ros/colliders.py), through the
functions the node's callbacks call: TF poses (a fake tf2 buffer behind the node's real
`TfLookup`, as tf2_ros has no wheels on the pip path), TwistStamped velocities, and
``colliders/add`` markers turned into collider declarations."""

from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import Point, TransformStamped, TwistStamped
from visualization_msgs.msg import Marker

from csm_ros.ros.colliders import poll_tf, spec_from_marker, twist_sample
from csm_ros.ros.commands import CommandError
from csm_ros.ros.frames import TfLookup
from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.contact.colliders import Collider, PoseRefused
from csm_ros.spec.errors import SceneError
from csm_ros.spec.interactions import validate_interaction
from factories import box_scene


class Tf:
    """tf2_ros.Buffer's lookup_transform over a dict (target, source) -> TransformStamped."""

    def __init__(self):
        self.frames: dict = {}

    def set(self, source, xyz, q=(0.0, 0.0, 0.0, 1.0), t=0.0, target="world"):
        msg = TransformStamped()
        msg.header.frame_id, msg.child_frame_id = target, source
        ns = int(round(t * 1e9))
        msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 10**9, ns % 10**9
        tr, r = msg.transform.translation, msg.transform.rotation
        tr.x, tr.y, tr.z = xyz
        r.x, r.y, r.z, r.w = q
        self.frames[(target, source)] = msg

    def lookup_transform(self, target, source, time, timeout=None):
        if (target, source) not in self.frames:
            raise LookupError(f'"{source}" passed to lookupTransform argument source_frame does not exist')
        return self.frames[(target, source)]


def sim_with(*colliders):
    scene = box_scene(size=(0.3, 0.2, 0.2), spacing=0.05, n_clusters=4,
                      params={"solver.device": "cpu", "solver.gravity": (0.0, 0.0, 0.0)})
    sim = Simulation(scene, scene_params(scene))
    for name, c in colliders:
        sim.control.add(name, c)
    return sim


def test_a_collider_on_tf_follows_its_frame_and_bad_lookups_are_counted():
    """pose_source tf: the latest transform of its frame_id becomes a pose sample when it is
    new; the collider reaches it; an unknown frame and a far-future stamp are refused and
    counted; the same transform looked up again is not taken twice."""
    tf = Tf()
    link = Collider("sphere", (0.05,), position=(0.0, 1.0, 0.0), frame_id="link", pose_source="tf")
    lost = Collider("box", (0.1, 0.1, 0.1), position=(0.0, -1.0, 0.0), frame_id="nowhere", pose_source="tf")
    on_topic = Collider("sphere", (0.05,), position=(1.0, 1.0, 0.0))  # pose_source topic: not looked up
    sim = sim_with(("link", link), ("lost", lost), ("on_topic", on_topic))
    lookup, taken = TfLookup(tf), {}
    dt = sim.params.solver_dt
    tf.set("link", (0.5, 1.0, 0.0), t=2 * dt)
    tf.set("on_topic", (9.0, 9.0, 9.0))
    reasons = poll_tf(sim.control.of_type(Collider), lookup, "world", taken)
    assert len(reasons) == 1 and "nowhere" in reasons[0]
    assert lost.refused["unknown_frame"] == 1 and link.accepted == 1 and on_topic.accepted == 0
    for _ in range(3):
        sim.step()
    p, _ = link.pose_at(sim.time)
    np.testing.assert_allclose(p, (0.5, 1.0, 0.0), atol=1e-12)  # reached at the transform's stamp
    assert poll_tf(sim.control.of_type(Collider), lookup, "world", taken) == [reasons[0]]
    assert link.accepted == 1  # unchanged transform: no new sample
    q = (0.0, 0.0, math.sin(0.25), math.cos(0.25))
    tf.set("link", (0.2, 1.0, 0.0), q, t=sim.time + 2 * dt)  # moves on, turning
    poll_tf(sim.control.of_type(Collider), lookup, "world", taken)
    for _ in range(2):
        sim.step()
    p, o = link.pose_at(sim.time)
    np.testing.assert_allclose(p, (0.2, 1.0, 0.0), atol=1e-12)
    np.testing.assert_allclose(o, q, atol=1e-12)
    # the stage drives the device rows with it: the motion row's end position is the frame's
    stage = sim.solver.collider_stage
    np.testing.assert_allclose(stage.motion.numpy()[stage.names.index("link"), 7:10], (0.2, 1.0, 0.0), atol=1e-6)
    tf.set("link", (0.0, 1.0, 0.0), t=sim.time + 1000.0)  # far in the future
    reasons = poll_tf(sim.control.of_type(Collider), lookup, "world", taken)
    assert link.refused["future"] == 1 and any("link (tf)" in r for r in reasons)
    tf.set("link", (0.0, 1.0, 0.0), t=dt)  # older than the accepted one
    poll_tf(sim.control.of_type(Collider), lookup, "world", taken)
    assert link.refused["out_of_order"] == 1 and link.accepted == 2


def twist(lin=(0.0, 0.0, 0.0), ang=(0.0, 0.0, 0.0), t=0.0, frame=""):
    msg = TwistStamped()
    msg.header.frame_id = frame
    ns = int(round(t * 1e9))
    msg.header.stamp.sec, msg.header.stamp.nanosec = ns // 10**9, ns % 10**9
    msg.twist.linear.x, msg.twist.linear.y, msg.twist.linear.z = lin
    msg.twist.angular.x, msg.twist.angular.y, msg.twist.angular.z = ang
    return msg


def test_twist_messages_are_taken_and_bad_ones_refused_and_counted():
    c = Collider("sphere", (0.1,), parent_frame="lab")
    twist_sample(c, twist((1.0, 0.0, 0.0), t=0.5), "world")
    twist_sample(c, twist((2.0, 0.0, 0.0), (0.0, 0.0, 1.0), t=0.6, frame="lab"), "world")
    assert c.twists_accepted == 2
    assert c.twist_at(0.4) is None  # none in force yet: the velocity comes from the poses
    lin, ang = c.twist_at(0.55)
    np.testing.assert_allclose(lin, (1.0, 0.0, 0.0))
    lin, ang = c.twist_at(0.7)
    np.testing.assert_allclose(lin, (2.0, 0.0, 0.0))
    np.testing.assert_allclose(ang, (0.0, 0.0, 1.0))
    for msg, reason in [(twist((math.nan, 0.0, 0.0)), "not_finite"), (twist(ang=(math.inf, 0.0, 0.0)), "not_finite"),
                        (twist(frame="elbow"), "unknown_frame"), (twist(t=0.55), "out_of_order"),
                        (twist(t=1000.0), "future")]:
        with pytest.raises(PoseRefused) as exc:
            twist_sample(c, msg, "world")
        assert exc.value.reason == reason
    assert c.twist_refused == {"not_finite": 2, "unknown_frame": 1, "out_of_order": 1, "future": 1}
    assert c.twists_accepted == 2


def marker(kind, scale, ns="cup", frame="world", action=Marker.ADD, text="", points=()):
    m = Marker(ns=ns, type=kind, action=action, text=text)
    m.header.frame_id = frame
    m.pose.position.x, m.pose.orientation.w = 0.3, 1.0
    m.scale.x, m.scale.y, m.scale.z = scale
    m.points = [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in points]
    return m


def declared(m):
    """The validated collider of a colliders/add marker (what the node's control applies)."""
    return validate_interaction(None, "colliders/add", spec_from_marker(m).spec, "collider")


def test_markers_declare_colliders_in_solid_primitive_dimensions():
    box = declared(marker(Marker.CUBE, (0.1, 0.2, 0.3), text="{grasp: true, friction: 0.9, frame_id: tool0}"))
    assert box["shape"] == "box" and box["dimensions"] == (0.1, 0.2, 0.3) and box["position"] == (0.3, 0.0, 0.0)
    assert box["grasp"] and box["friction"] == 0.9 and box["frame_id"] == "tool0" and box["parent_frame"] == "world"
    assert declared(marker(Marker.SPHERE, (0.2, 0.2, 0.2)))["dimensions"] == (0.1,)  # radius
    assert declared(marker(Marker.CYLINDER, (0.2, 0.2, 0.5)))["dimensions"] == (0.5, 0.1)  # height, radius
    # a closed tetrahedron as a triangle list (3 points a triangle, outward winding)
    a, b, c, d = (0, 0, 0), (1, 0, 0), (0, 1, 0), (0, 0, 1)
    mesh = declared(marker(Marker.TRIANGLE_LIST, (0.1, 0.1, 0.1), points=[a, c, b, a, b, d, a, d, c, b, c, d]))
    assert mesh["shape"] == "mesh" and len(mesh["triangles"]) == 4 and len(mesh["vertices"]) == 4
    assert np.abs(mesh["vertices"]).max() == pytest.approx(0.1)  # scaled
    removal = spec_from_marker(marker(Marker.CUBE, (1, 1, 1), action=Marker.DELETE))
    assert removal.remove == "cup"


@pytest.mark.parametrize("m, match", [
    (marker(Marker.ARROW, (1, 1, 1)), "not a collider shape"),
    (marker(Marker.SPHERE, (0.1, 0.2, 0.1)), "ellipsoid"),
    (marker(Marker.CYLINDER, (0.1, 0.2, 0.1)), "circular"),
    (marker(Marker.TRIANGLE_LIST, (1, 1, 1), points=[(0, 0, 0), (1, 0, 0)]), "3 points per triangle"),
    (marker(Marker.CUBE, (1, 1, 1), text="[1, 2]"), "mapping"),
    (marker(Marker.CUBE, (1, 1, 1), text="{dimensions: [1]}"), "comes from the marker"),
    (marker(Marker.CUBE, (1, 1, 1), action=Marker.DELETEALL), "not ADD"),
])
def test_markers_that_are_no_collider_are_refused_with_the_reason(m, match):
    with pytest.raises(CommandError, match=match):
        spec_from_marker(m)


def test_marker_values_are_checked_like_any_collider():
    with pytest.raises(SceneError, match="dimensions"):
        declared(marker(Marker.CUBE, (0.1, 0.0, 0.1)))  # a zero size
    with pytest.raises(SceneError, match="closed"):
        declared(marker(Marker.TRIANGLE_LIST, (1, 1, 1), points=[(0, 0, 0), (1, 0, 0), (0, 1, 0)]))
    with pytest.raises(SceneError, match="name"):
        declared(marker(Marker.CUBE, (1, 1, 1), ns=""))
