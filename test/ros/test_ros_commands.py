"""Command validation: Odometry -> command tuples, and the reasons for refusals."""

import math

import numpy as np
import pytest
from nav_msgs.msg import Odometry

from csm_ros.ros.commands import (CommandError, ImpulseCommand, PlaneCommand, PlaneRemovalCommand,
                                  ProjectileCommand, impulse_from_odometry, plane_from_odometry,
                                  projectile_from_odometry, quaternion_z_axis)


def odom(pos=(0.0, 0.0, 0.0), lin=(0.0, 0.0, 0.0), ang=(0.0, 0.0, 0.0), quat=(0.0, 0.0, 0.0, 1.0), frame="world",
         child="", radius=0.0):
    m = Odometry()
    m.header.frame_id = frame
    m.child_frame_id = child
    p = m.pose.pose
    p.position.x, p.position.y, p.position.z = pos
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = quat
    t = m.twist.twist
    t.linear.x, t.linear.y, t.linear.z = lin
    t.angular.x, t.angular.y, t.angular.z = ang
    cov = list(m.pose.covariance)
    cov[0] = radius
    m.pose.covariance = cov
    return m


def test_impulse():
    c = impulse_from_odometry(odom((1, 2, 3), (4, 5, 6), (0, 0, 1)), frame_id="world", radius=0.2)
    assert c == ImpulseCommand((1.0, 2.0, 3.0), 0.2, (4.0, 5.0, 6.0), (0.0, 0.0, 1.0))


def test_radius_override_and_refusals():
    assert impulse_from_odometry(odom(radius=0.5), frame_id="world", radius=0.2).radius == 0.5
    with pytest.raises(CommandError, match="negative radius"):
        impulse_from_odometry(odom(radius=-0.1), frame_id="world", radius=0.2)
    with pytest.raises(CommandError, match="not finite"):
        impulse_from_odometry(odom(radius=math.inf), frame_id="world", radius=0.2)
    with pytest.raises(CommandError, match="negative radius"):
        projectile_from_odometry(odom(radius=-1.0), frame_id="world", radius=0.2, momentum_scale=0.0)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
@pytest.mark.parametrize("where", ["pos", "lin", "ang"])
def test_non_finite_refused(bad, where):
    kw = {where: (0.0, bad, 0.0)}
    with pytest.raises(CommandError, match="not finite"):
        impulse_from_odometry(odom(**kw), frame_id="world", radius=0.1)
    if where != "ang":
        with pytest.raises(CommandError, match="not finite"):
            projectile_from_odometry(odom(**kw), frame_id="world", radius=0.1, momentum_scale=0.0)
        with pytest.raises(CommandError, match="not finite"):
            plane_from_odometry(odom(child="p", **kw), frame_id="world")


def test_frames():
    assert impulse_from_odometry(odom(frame=""), frame_id="world", radius=0.1).radius == 0.1
    assert impulse_from_odometry(odom(frame="/world"), frame_id="world", radius=0.1).radius == 0.1
    with pytest.raises(CommandError, match="unknown frame 'map'"):
        impulse_from_odometry(odom(frame="map"), frame_id="world", radius=0.1)
    with pytest.raises(CommandError, match="unknown frame"):
        plane_from_odometry(odom(frame="base_link", child="p"), frame_id="world")


def test_projectile():
    c = projectile_from_odometry(odom((0, 1, 0), (0, -5, 0)), frame_id="world", radius=0.05, momentum_scale=0.5)
    assert c == ProjectileCommand((0.0, 1.0, 0.0), (0.0, -5.0, 0.0), 0.05, 0.5)


def test_plane_normal_is_orientation_z_axis():
    s = math.sqrt(0.5)
    c = plane_from_odometry(odom((0, -1, 0), (0, 0.1, 0), quat=(-s, 0.0, 0.0, s), child="floor"), frame_id="world")
    assert isinstance(c, PlaneCommand) and c.name == "floor"
    np.testing.assert_allclose(c.normal, (0.0, 1.0, 0.0), atol=1e-12)  # -90 deg about x takes z to +y
    assert c.velocity == (0.0, 0.1, 0.0)
    # un-normalised quaternions are accepted
    np.testing.assert_allclose(plane_from_odometry(odom(quat=(0, 0, 0, 3.0), child="p"), frame_id="world").normal,
                               (0, 0, 1))


def test_quaternion_z_axis_random_rotations():
    rng = np.random.default_rng(1)
    for q in rng.normal(size=(20, 4)):
        x, y, z, w = q / np.linalg.norm(q)
        R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                      [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                      [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])

        class Q:
            pass
        qq = Q()
        qq.x, qq.y, qq.z, qq.w = q
        np.testing.assert_allclose(quaternion_z_axis(qq), R[:, 2], atol=1e-12)


def test_plane_refusals_and_removal():
    with pytest.raises(CommandError, match="unknown plane"):
        plane_from_odometry(odom(child=""), frame_id="world")
    with pytest.raises(CommandError, match="too close to zero"):
        plane_from_odometry(odom(child="p", quat=(1e-14, 0, 0, 0)), frame_id="world")
    assert plane_from_odometry(odom(child="p", quat=(0, 0, 0, 0)), frame_id="world") == PlaneRemovalCommand("p")
