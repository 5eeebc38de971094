"""Frames: the simulation frame on /tf_static, and commands stamped in other frames.

The simulation frame is `output.frame_id`. With `output.parent_frame_id` set, the node
publishes the static transform parent -> simulation frame (`output.frame_translation` [m],
`output.frame_rotation` roll/pitch/yaw [rad]). A command stamped in another frame is brought
into the simulation frame through a tf2 buffer: points (positions) get rotation and
translation, directions (velocities, angular velocities, plane normals) the rotation only.

Both need `tf2_ros`, which comes with a full ROS 2 install; the pip path has no tf2 wheels, so
there `tf_support` returns None and the node refuses commands in other frames ("no tf lookup")
and publishes no transform. The transform arithmetic here needs only NumPy and geometry_msgs.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from geometry_msgs.msg import TransformStamped

from csm_ros.solver.commands.control import CommandError
from csm_ros.solver.sensors.depth import quaternion_matrix


@dataclass(frozen=True)
class RigidTransform:
    """p_target = rotation @ p_source + translation.

    Attributes:
        rotation: (3, 3) rotation matrix [1].
        translation: (3,) translation [m].
    """

    rotation: np.ndarray
    translation: np.ndarray

    def point(self, p) -> tuple[float, float, float]:
        """A position [m] in the target frame."""
        return tuple(float(c) for c in self.rotation @ np.asarray(p, np.float64) + self.translation)

    def vector(self, v) -> tuple[float, float, float]:
        """A direction, velocity [m/s] or angular velocity [rad/s] in the target frame."""
        return tuple(float(c) for c in self.rotation @ np.asarray(v, np.float64))


def rotation_from_quaternion(x: float, y: float, z: float, w: float) -> np.ndarray:
    """(3, 3) rotation matrix of a quaternion (normalised here; zero or non-finite refused)."""
    try:
        return quaternion_matrix((x, y, z, w))
    except ValueError:
        raise CommandError(f"transform rotation {(float(x), float(y), float(z), float(w))} is not a rotation") from None


def quaternion_from_rpy(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of roll about x, then pitch about y, then yaw about z (fixed axes) [rad]."""
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    return (sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy, cr * cp * cy + sr * sp * sy)


def from_transform_msg(msg: TransformStamped) -> RigidTransform:
    """The RigidTransform of a geometry_msgs/TransformStamped (as tf2's lookup_transform returns)."""
    t, q = msg.transform.translation, msg.transform.rotation
    return RigidTransform(rotation_from_quaternion(q.x, q.y, q.z, q.w),
                          np.array([t.x, t.y, t.z], np.float64))


def static_transform(parent: str, child: str, translation, rpy) -> TransformStamped:
    """The parent -> child TransformStamped (stamp 0: a static transform holds at all times)."""
    msg = TransformStamped()
    msg.header.frame_id, msg.child_frame_id = parent, child
    msg.transform.translation.x, msg.transform.translation.y, msg.transform.translation.z = map(float, translation)
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = quaternion_from_rpy(*map(float, rpy))
    return msg


def transform_command(command, transform: RigidTransform):
    """`command` (a dataclass with class attributes POINTS and VECTORS naming its position and
    direction fields) expressed in the target frame of `transform`."""
    changes = {name: transform.point(getattr(command, name)) for name in command.POINTS}
    changes.update({name: transform.vector(getattr(command, name)) for name in command.VECTORS})
    return dataclasses.replace(command, **changes)


class TfLookup:
    """Transforms to the simulation frame from a tf2 buffer.

    `buffer` is anything with tf2_ros.Buffer's ``lookup_transform(target_frame, source_frame,
    time, timeout)`` returning a TransformStamped; the latest transform is used and the call
    never blocks (it runs in the executor).
    """

    def __init__(self, buffer, time_type=None):
        self.buffer = buffer
        if time_type is None:
            from rclpy.time import Time as time_type
        self._latest = time_type()

    def __call__(self, target: str, source: str) -> RigidTransform:
        return from_transform_msg(self.stamped(target, source))

    def stamped(self, target: str, source: str) -> TransformStamped:
        """The latest transform from `source` to `target` as the buffer has it (its stamp
        included); CommandError when there is none (unknown frame, no connection)."""
        from rclpy.duration import Duration
        try:
            return self.buffer.lookup_transform(target, source, self._latest, Duration())
        except Exception as e:  # noqa: BLE001 - tf2's lookup, connectivity and extrapolation errors
            raise CommandError(f"no transform from '{source}' to '{target}': {e}") from None


@dataclass(frozen=True)
class TfSupport:
    """What the node holds where tf2_ros is importable: the lookup of command frames, the
    broadcaster of the simulation frame and the listener that fills the buffer."""

    lookup: TfLookup
    broadcaster: object
    listener: object


def tf_support(node) -> TfSupport | None:
    """The tf2 objects of `node`, or None where tf2_ros is not importable (the pip path)."""
    try:
        import tf2_ros
    except ImportError:
        return None
    buffer = tf2_ros.Buffer()
    return TfSupport(TfLookup(buffer), tf2_ros.StaticTransformBroadcaster(node),
                     tf2_ros.TransformListener(buffer, node, spin_thread=False))
