"""Validation of the command topics (`impulse`, `projectile`, `plane`, all nav_msgs/Odometry).

Each ``*_from_odometry`` function turns a message into a plain command (with an
``apply(control, time)`` the simulation thread calls at a step boundary) or raises
`CommandError` whose message is the reason the command was refused. Nothing here touches
the solver or ROS graph: the node logs the reason, counts it in its diagnostics and drops
the command, so a bad command never stops the simulation.

Conventions (SI units, REP-103):

- every coordinate, velocity and radius must be finite and at most 1e6 in magnitude
  (`csm_ros.solver.commands.control.MAX_MAGNITUDE`: the device computes in float32).

- ``header.frame_id`` empty means the simulation frame (`output.frame_id`). Another frame is
  looked up through tf (`lookup`, see `csm_ros.ros.frames`: positions get rotation and
  translation, velocities and normals the rotation) where tf2_ros is importable; without it
  (the pip path) any other frame is refused ("no tf lookup").
- ``pose.pose.position``: impulse centre / projectile start / point on the plane [m].
- ``twist.twist.linear``: velocity change [m/s] (impulse), projectile velocity [m/s], plane
  velocity [m/s]; ``twist.twist.angular``: angular velocity change about the impulse centre
  [rad/s] (impulse only; ignored otherwise).
- ``pose.pose.orientation`` (plane only): the plane normal is the orientation's z axis; the
  quaternion need not be normalised but must not be zero.
- ``child_frame_id`` (plane only): plane name; a new name adds a barrier plane. An orientation
  of all zeros (x = y = z = w = 0) removes the named plane; removing an unknown plane is refused.
- ``pose.covariance[0]`` (impulse, projectile): optional radius [m] for this command; 0 (the
  default) uses the `impulse.radius` / `projectile.radius` parameter; negative is refused.

The `interaction` topic (std_msgs/String) takes one YAML (or JSON) mapping in the scene-file
format of `csm_ros.spec.interactions` (``type``, ``name`` and the type's fields): a new name
adds the interaction, an existing name replaces it, and ``{name: NAME, remove: true}`` removes
it. The fields are validated when the simulation thread applies it (as a scene file's are).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, ClassVar

import numpy as np

from csm_ros.ros.frames import RigidTransform, transform_command
from csm_ros.solver.commands.control import MAX_MAGNITUDE, CommandError

#: ``lookup(target_frame, source_frame) -> RigidTransform`` (raises CommandError), or None: no tf.
Lookup = Callable[[str, str], RigidTransform] | None

__all__ = ["CommandError", "ImpulseCommand", "InteractionCommand", "PlaneCommand", "PlaneRemovalCommand",
           "ProjectileCommand", "impulse_from_odometry", "interaction_from_string", "plane_from_odometry",
           "projectile_from_odometry", "quaternion_z_axis"]


@dataclass(frozen=True)
class ImpulseCommand:
    """Velocity change of every particle within `radius` of `center`.

    Attributes:
        center: (3,) centre [m].
        radius: radius of influence [m].
        linear: (3,) velocity change [m/s].
        angular: (3,) angular velocity change about `center` [rad/s].
    """

    topic: ClassVar[str] = "impulse"
    POINTS: ClassVar[tuple[str, ...]] = ("center",)
    VECTORS: ClassVar[tuple[str, ...]] = ("linear", "angular")

    center: tuple[float, float, float]
    radius: float
    linear: tuple[float, float, float]
    angular: tuple[float, float, float]

    def apply(self, control, time: float) -> None:
        """Queue it in `control` (`csm_ros.solver.commands.control.Control`); `time` [s] unused."""
        control.add_impulse(self.center, self.radius, self.linear, self.angular)


@dataclass(frozen=True)
class ProjectileCommand:
    """A sphere flying from `start` with constant `velocity`.

    Attributes:
        start: (3,) start position [m].
        velocity: (3,) velocity [m/s].
        radius: sphere radius [m].
        momentum_scale: fraction of the projectile velocity given to touched particles [1].
    """

    topic: ClassVar[str] = "projectile"
    POINTS: ClassVar[tuple[str, ...]] = ("start",)
    VECTORS: ClassVar[tuple[str, ...]] = ("velocity",)

    start: tuple[float, float, float]
    velocity: tuple[float, float, float]
    radius: float
    momentum_scale: float

    def apply(self, control, time: float) -> None:
        """Launch it from `start` at simulated time `time` [s]."""
        control.add_projectile(self.start, self.velocity, self.radius, self.momentum_scale, time=time)


@dataclass(frozen=True)
class PlaneCommand:
    """Create or move a named barrier plane.

    Attributes:
        name: plane name.
        point: (3,) a point on the plane [m].
        normal: (3,) unit normal, pointing into the allowed half-space.
        velocity: (3,) plane velocity [m/s].
    """

    topic: ClassVar[str] = "plane"
    POINTS: ClassVar[tuple[str, ...]] = ("point",)
    VECTORS: ClassVar[tuple[str, ...]] = ("normal", "velocity")

    name: str
    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    velocity: tuple[float, float, float]

    def apply(self, control, time: float) -> None:
        """Create or move the plane as of simulated time `time` [s]."""
        control.set_plane(self.name, self.point, self.normal, self.velocity, time=time)


@dataclass(frozen=True)
class InteractionCommand:
    """Add or replace a named interaction (`spec`: a scene-format mapping), or remove `name`."""

    topic: ClassVar[str] = "interaction"
    spec: dict
    remove: str | None = None

    def apply(self, control, time: float) -> None:
        """Remove `remove`, or add / replace `spec` born at simulated time `time` [s]."""
        if self.remove is not None:
            control.remove(self.remove)
        else:
            control.add_spec(self.spec, time=time)


@dataclass(frozen=True)
class PlaneRemovalCommand:
    """Remove the barrier plane `name` (refused later if no such plane exists)."""

    topic: ClassVar[str] = "plane"
    name: str

    def apply(self, control, time: float) -> None:
        """Remove the plane (`CommandError` if there is none of that name)."""
        control.remove_plane(self.name)


def _vec(v, what: str) -> tuple[float, float, float]:
    out = (float(v.x), float(v.y), float(v.z))
    if not all(math.isfinite(c) for c in out):
        raise CommandError(f"{what} is not finite: {out}")
    if max(abs(c) for c in out) > MAX_MAGNITUDE:
        raise CommandError(f"{what}: |value| must be <= {MAX_MAGNITUDE:g} (SI units), got {out}")
    return out


def _frame_transform(msg, frame_id: str, lookup: Lookup) -> RigidTransform | None:
    """The transform from the message's frame to `frame_id` (None: already in it)."""
    got, sim = msg.header.frame_id.lstrip("/"), frame_id.lstrip("/")
    if not got or got == sim:
        return None
    if lookup is None:
        raise CommandError(f"unknown frame '{msg.header.frame_id}' (commands are taken in "
                           f"'{frame_id}' or with an empty frame_id; no tf lookup)")
    return lookup(sim, got)


def _in_frame(command, transform: RigidTransform | None):
    """`command` in the simulation frame; the magnitudes are checked again after the transform."""
    if transform is None:
        return command
    command = transform_command(command, transform)
    for name in command.POINTS + command.VECTORS:
        value = getattr(command, name)
        if max(abs(c) for c in value) > MAX_MAGNITUDE:
            raise CommandError(f"{command.topic} {name}: |value| must be <= {MAX_MAGNITUDE:g} (SI units) in the "
                               f"simulation frame, got {value} after the transform")
    return command


def _radius(msg, default: float) -> float:
    r = float(msg.pose.covariance[0])
    if math.isnan(r) or math.isinf(r):
        raise CommandError(f"radius (pose.covariance[0]) is not finite: {r}")
    if r < 0.0:
        raise CommandError(f"negative radius (pose.covariance[0]) {r} m")
    if r == 0.0:
        r = float(default)
    if not (math.isfinite(r) and r > 0.0):
        raise CommandError(f"radius {r} m is not a positive finite number")
    if r > MAX_MAGNITUDE:
        raise CommandError(f"radius {r} m is above {MAX_MAGNITUDE:g} m")
    return r


def quaternion_z_axis(q) -> tuple[float, float, float]:
    """The z axis of orientation `q` (geometry_msgs/Quaternion, normalised here)."""
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    if not all(math.isfinite(c) for c in (x, y, z, w)):
        raise CommandError(f"orientation is not finite: {(x, y, z, w)}")
    big = max(abs(x), abs(y), abs(z), abs(w))
    if big > 0.0:  # scale first: squares of components above ~1e154 overflow
        x, y, z, w = x / big, y / big, z / big, w / big
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if big < 1e-12 or n < 1e-12:
        raise CommandError(f"orientation {(x, y, z, w)} is too close to zero; its z axis (the plane normal) "
                           "is undefined")
    x, y, z, w = x / n, y / n, z / n, w / n
    axis = np.array([2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)])
    axis /= np.linalg.norm(axis)
    return tuple(float(c) for c in axis)


def impulse_from_odometry(msg, *, frame_id: str, radius: float, lookup: Lookup = None) -> ImpulseCommand:
    """Validate an `impulse` message; `radius` is the `impulse.radius` parameter [m]."""
    transform = _frame_transform(msg, frame_id, lookup)
    center = _vec(msg.pose.pose.position, "impulse position")
    linear = _vec(msg.twist.twist.linear, "impulse twist.linear")
    angular = _vec(msg.twist.twist.angular, "impulse twist.angular")
    return _in_frame(ImpulseCommand(center, _radius(msg, radius), linear, angular), transform)


def projectile_from_odometry(msg, *, frame_id: str, radius: float, momentum_scale: float,
                             lookup: Lookup = None) -> ProjectileCommand:
    """Validate a `projectile` message; `radius` and `momentum_scale` are the parameters."""
    transform = _frame_transform(msg, frame_id, lookup)
    start = _vec(msg.pose.pose.position, "projectile position")
    velocity = _vec(msg.twist.twist.linear, "projectile twist.linear")
    if not math.isfinite(momentum_scale) or momentum_scale < 0.0 or momentum_scale > MAX_MAGNITUDE:
        raise CommandError(f"momentum scale {momentum_scale} is not a number in [0, {MAX_MAGNITUDE:g}]")
    return _in_frame(ProjectileCommand(start, velocity, _radius(msg, radius), float(momentum_scale)), transform)


def plane_from_odometry(msg, *, frame_id: str, lookup: Lookup = None) -> PlaneCommand | PlaneRemovalCommand:
    """Validate a `plane` message (name in child_frame_id, normal = orientation z axis; an
    all-zero orientation asks to remove the plane)."""
    transform = _frame_transform(msg, frame_id, lookup)
    name = msg.child_frame_id.strip()
    if not name:
        raise CommandError("unknown plane: child_frame_id (the plane name) is empty")
    q = msg.pose.pose.orientation
    if q.x == 0.0 and q.y == 0.0 and q.z == 0.0 and q.w == 0.0:
        return PlaneRemovalCommand(name)
    point = _vec(msg.pose.pose.position, "plane position")
    velocity = _vec(msg.twist.twist.linear, "plane twist.linear")
    normal = quaternion_z_axis(msg.pose.pose.orientation)
    return _in_frame(PlaneCommand(name, point, normal, velocity), transform)


def interaction_from_string(text: str) -> InteractionCommand:
    """Parse an `interaction` message body (YAML/JSON mapping); field checks happen in Control."""
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CommandError(f"interaction: not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(doc, dict):
        raise CommandError(f"interaction: expected a mapping with 'type' and 'name', got {type(doc).__name__}")
    if doc.get("remove") is not None:
        name = doc.get("name")
        if doc.get("remove") is not True or not isinstance(name, str) or not name:
            raise CommandError("interaction: removal takes exactly {name: NAME, remove: true}")
        return InteractionCommand({}, remove=name)
    return InteractionCommand(doc)
