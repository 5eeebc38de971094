"""Frames without tf2 (no wheels on the pip path): the transform arithmetic, commands brought
into the simulation frame through a fake tf2 buffer, the static transform message, and the
double parameters that `ros2 param load` hands over as text."""

from __future__ import annotations

import math

import numpy as np
import pytest
from geometry_msgs.msg import TransformStamped
from rclpy.parameter import Parameter

from csm_ros.ros.commands import (CommandError, impulse_from_odometry, plane_from_odometry,
                                  projectile_from_odometry)
from csm_ros.ros.frames import (TfLookup, from_transform_msg, quaternion_from_rpy, rotation_from_quaternion,
                                static_transform)
from csm_ros.ros.parameters import double_from_text
from test_ros_node import odom

#: robot frame in the simulation frame: turned 90 degrees about z, origin at (1, 2, 3)
QUARTER_TURN_Z = (0.0, 0.0, math.sqrt(0.5), math.sqrt(0.5))


class FakeBuffer:
    """tf2_ros.Buffer's lookup_transform for one known pair of frames."""

    def __init__(self, target: str, source: str, translation, rotation):
        self.pair = (target, source)
        self.msg = TransformStamped()
        self.msg.header.frame_id, self.msg.child_frame_id = target, source
        t, r = self.msg.transform.translation, self.msg.transform.rotation
        t.x, t.y, t.z = translation
        r.x, r.y, r.z, r.w = rotation
        self.calls = []

    def lookup_transform(self, target, source, time, timeout=None):
        self.calls.append((target, source, time, timeout))
        if (target, source) != self.pair:
            raise LookupError(f'"{source}" passed to lookupTransform argument source_frame does not exist')
        return self.msg


@pytest.fixture
def lookup():
    return TfLookup(FakeBuffer("world", "robot", (1.0, 2.0, 3.0), QUARTER_TURN_Z))


def test_impulse_positions_and_velocities(lookup):
    c = impulse_from_odometry(odom(pos=(1.0, 0.0, 0.0), lin=(1.0, 0.0, 0.0), frame="robot"),
                              frame_id="world", radius=0.1, lookup=lookup)
    np.testing.assert_allclose(c.center, (1.0, 3.0, 3.0), atol=1e-12)  # rotated, then shifted
    np.testing.assert_allclose(c.linear, (0.0, 1.0, 0.0), atol=1e-12)  # rotated only
    assert c.radius == 0.1
    target, source, _, timeout = lookup.buffer.calls[-1]
    assert (target, source) == ("world", "robot") and timeout is not None  # non-blocking lookup


def test_angular_velocity_is_rotated(lookup):
    m = odom(frame="robot")
    m.twist.twist.angular.x = 2.0
    c = impulse_from_odometry(m, frame_id="world", radius=0.1, lookup=lookup)
    np.testing.assert_allclose(c.angular, (0.0, 2.0, 0.0), atol=1e-12)


def test_projectile_and_plane(lookup):
    p = projectile_from_odometry(odom(pos=(0.0, 1.0, 0.0), lin=(0.0, 5.0, 0.0), frame="robot"),
                                 frame_id="world", radius=0.05, momentum_scale=1.0, lookup=lookup)
    np.testing.assert_allclose(p.start, (0.0, 2.0, 3.0), atol=1e-12)
    np.testing.assert_allclose(p.velocity, (-5.0, 0.0, 0.0), atol=1e-12)
    # plane normal = orientation z axis, tilted to +x in the robot frame -> +y in the world
    s = math.sqrt(0.5)
    q = (0.0, s, 0.0, s)  # 90 degrees about y: z axis -> +x
    pl = plane_from_odometry(odom(pos=(0.0, 0.0, 0.0), lin=(0.0, 0.0, 1.0), frame="robot", child="wall", quat=q),
                             frame_id="world", lookup=lookup)
    np.testing.assert_allclose(pl.normal, (0.0, 1.0, 0.0), atol=1e-9)
    np.testing.assert_allclose(pl.point, (1.0, 2.0, 3.0), atol=1e-12)
    np.testing.assert_allclose(pl.velocity, (0.0, 0.0, 1.0), atol=1e-12)


def test_simulation_frame_and_unknown_frame(lookup):
    c = impulse_from_odometry(odom(pos=(1.0, 0.0, 0.0), frame="world"), frame_id="world", radius=0.1, lookup=lookup)
    assert c.center == (1.0, 0.0, 0.0) and not lookup.buffer.calls  # no lookup in the simulation frame
    with pytest.raises(CommandError, match="no transform from 'map' to 'world'"):
        impulse_from_odometry(odom(frame="map"), frame_id="world", radius=0.1, lookup=lookup)
    with pytest.raises(CommandError, match="no tf lookup"):
        impulse_from_odometry(odom(frame="robot"), frame_id="world", radius=0.1)  # the pip path


def test_transformed_magnitude_is_checked_again():
    far = TfLookup(FakeBuffer("world", "far", (9.9e5, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0)))
    with pytest.raises(CommandError, match="in the simulation frame, got .* after the transform"):
        impulse_from_odometry(odom(pos=(2e4, 0.0, 0.0), frame="far"), frame_id="world", radius=0.1, lookup=far)


def test_rpy_and_static_transform():
    for rpy in [(0.3, -0.2, 1.1), (math.pi, 0.0, 0.0), (0.0, 0.0, -2.5)]:
        r = rotation_from_quaternion(*quaternion_from_rpy(*rpy))
        roll, pitch, yaw = rpy
        rx = np.array([[1, 0, 0], [0, math.cos(roll), -math.sin(roll)], [0, math.sin(roll), math.cos(roll)]])
        ry = np.array([[math.cos(pitch), 0, math.sin(pitch)], [0, 1, 0], [-math.sin(pitch), 0, math.cos(pitch)]])
        rz = np.array([[math.cos(yaw), -math.sin(yaw), 0], [math.sin(yaw), math.cos(yaw), 0], [0, 0, 1]])
        np.testing.assert_allclose(r, rz @ ry @ rx, atol=1e-12)
    msg = static_transform("map", "world", (1.0, 2.0, 3.0), (0.0, 0.0, math.pi / 2))
    assert (msg.header.frame_id, msg.child_frame_id) == ("map", "world")
    assert msg.header.stamp.sec == 0 and msg.header.stamp.nanosec == 0
    t = from_transform_msg(msg)
    np.testing.assert_allclose(t.point((1.0, 0.0, 0.0)), (1.0, 3.0, 3.0), atol=1e-12)
    with pytest.raises(CommandError, match="not a rotation"):
        rotation_from_quaternion(0.0, 0.0, 0.0, 0.0)


@pytest.mark.parametrize("text,value", [("inf", math.inf), ("-inf", -math.inf), (".inf", math.inf),
                                        ("-.inf", -math.inf), ("1e-05", 1e-05), (" 2.5 ", 2.5)])
def test_double_from_text(text, value):
    p = double_from_text(Parameter("fracture.toughness_falloff", Parameter.Type.STRING, text))
    assert p.type_ == Parameter.Type.DOUBLE and p.value == value


def test_double_from_text_leaves_the_rest():
    for p in [Parameter("fracture.toughness_falloff", Parameter.Type.STRING, "soft"),  # refused later
              Parameter("output.frame_id", Parameter.Type.STRING, "inf"),  # a string parameter
              Parameter("use_sim_time", Parameter.Type.STRING, "inf"),  # not ours
              Parameter("solver.dt", Parameter.Type.DOUBLE, 0.01)]:
        assert double_from_text(p) is p
    nan = double_from_text(Parameter("solver.dt", Parameter.Type.STRING, "nan"))
    assert nan.type_ == Parameter.Type.DOUBLE and math.isnan(nan.value)  # then refused: "NaN is not allowed"
