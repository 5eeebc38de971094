"""Named interactions and their packed device tables.

Host side (NumPy, SI units) of everything that drives or obstructs particles, ALGORITHM.md
section 10 with decisions 7 and 8:

* `Grip` — moving, twisting, tilting and constraint planes. A grip holds the particles whose
  rest position r satisfies ``dot(normal, r) > offset`` (a particle held by several grips
  follows the first). Held particles are kinematic while the grip lives (``birth <= t <=
  birth + lifetime``) and are released afterwards (the reference never releases moving planes,
  pitfall 13). Twisting and tilting rotate about an axis through ``center`` (default
  ``offset * normal``, decision 7); the velocity is the chord of the exact rotation over the
  substep, so a grip turns at its angular velocity without spiralling outwards.
* `BarrierPlane` — a half-space ``dot(normal, x) >= dot(normal, point(t))`` moving with
  ``velocity``; the scene's static planes are barrier planes with zero velocity.
* `Cylinder` — an infinite cylinder obstacle.
* `Projectile` — a sphere flying at constant velocity.

`Control` (control.py) keeps them by name; `InteractionTables` packs a snapshot into device
arrays that the kernels in `kernels/grips.py` and `kernels/contact.py` read. Time enters the
kernels through the device clock, so moving interactions need no per-step upload.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from csm_ros.solver.data.precision import SINGLE, numpy_scalar

#: Grip kind codes shared with `kernels/grips.py`.
GRIP_KINDS = {"moving_plane": 0, "twisting_plane": 1, "tilting_plane": 2, "constraint_plane": 3}


@dataclass
class Grip:
    """A plane that holds the particles beyond it.

    Attributes:
        kind: one of `GRIP_KINDS`.
        normal: (3,) unit normal; held particles have ``dot(normal, r) > offset``.
        offset: [m].
        speed: moving plane: velocity along `normal` [m/s]; twisting/tilting: angular velocity
            [rad/s] about `axis` (right-handed); constraint: unused.
        axis: (3,) unit rotation axis (twisting: the normal; tilting: the tilt axis).
        center: (3,) a point on the rotation axis [m].
        lifetime: seconds after `birth` during which the grip holds (inf: forever).
        birth: simulated time the grip was added [s].
        width: the reference's unused width [m] (kept for round trips).
    """

    kind: str
    normal: np.ndarray
    offset: float
    speed: float = 0.0
    axis: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))
    center: np.ndarray = field(default_factory=lambda: np.zeros(3))
    lifetime: float = math.inf
    birth: float = 0.0
    width: float = 0.0

    def holds(self, rest_positions: np.ndarray) -> np.ndarray:
        """bool [N]: which rest positions [N, 3] this grip holds."""
        return np.asarray(rest_positions, np.float64) @ self.normal > self.offset

    def velocity_of(self, x: np.ndarray) -> np.ndarray:
        """Instantaneous grip velocity [m/s] at positions x [N, 3] (constraint: zero)."""
        x = np.atleast_2d(np.asarray(x, np.float64))
        if self.kind == "moving_plane":
            return np.broadcast_to(self.speed * self.normal, x.shape).copy()
        if self.kind in ("twisting_plane", "tilting_plane"):
            return self.speed * np.cross(self.axis, x - self.center)
        return np.zeros_like(x)


@dataclass
class BarrierPlane:
    """Half-space obstacle moving with constant velocity.

    Attributes:
        point: (3,) a point on the plane at time `birth` [m].
        normal: (3,) unit normal pointing into the allowed region.
        velocity: (3,) plane velocity [m/s] (only its normal part moves the plane; the whole
            vector is the surface velocity friction acts against).
        birth: simulated time at which the plane passes through `point` [s].
    """

    point: np.ndarray
    normal: np.ndarray
    velocity: np.ndarray = field(default_factory=lambda: np.zeros(3))
    birth: float = 0.0

    def offset_at(self, t: float) -> float:
        return float(self.normal @ self.point + (self.normal @ self.velocity) * (t - self.birth))


@dataclass
class Cylinder:
    """Infinite cylinder: axis direction `axis` (unit) through `support` [m], `radius` [m]."""

    axis: np.ndarray
    support: np.ndarray
    radius: float


@dataclass
class Projectile:
    """Sphere: centre ``start + (t - birth) velocity``; touched particles gain
    `momentum_scale` x velocity per reference step of contact."""

    start: np.ndarray       # (3,) centre at `birth` [m]
    velocity: np.ndarray    # (3,) [m/s]
    radius: float           # [m]
    momentum_scale: float   # [1]
    birth: float = 0.0      # [s]

    def center_at(self, t: float) -> np.ndarray:
        return self.start + (t - self.birth) * self.velocity


def interaction_from_spec(spec: dict, birth: float = 0.0):
    """The interaction object of one validated scene dict (`csm_ros.spec.interactions`)."""
    kind = spec["type"]
    if kind in GRIP_KINDS:
        n = np.asarray(spec["normal"], np.float64)
        offset = float(spec["offset"])
        axis = np.asarray(spec.get("tilt", n), np.float64) if kind == "tilting_plane" else n
        center = spec.get("center")
        center = offset * n if center is None else np.asarray(center, np.float64)
        speed = float(spec.get("velocity", spec.get("angular_velocity", 0.0)))
        return Grip(kind, n, offset, speed, axis, center, float(spec.get("lifetime", math.inf)), birth,
                    float(spec.get("width", 0.0)))
    if kind == "barrier_plane":
        return BarrierPlane(np.asarray(spec["point"], np.float64), np.asarray(spec["normal"], np.float64),
                            np.asarray(spec.get("velocity", (0.0, 0.0, 0.0)), np.float64), birth)
    if kind == "cylinder":
        return Cylinder(np.asarray(spec["axis"], np.float64), np.asarray(spec["support_point"], np.float64),
                        float(spec["radius"]))
    if kind == "projectile":
        return Projectile(np.asarray(spec["start"], np.float64), np.asarray(spec["velocity"], np.float64),
                          float(spec["radius"]), float(spec.get("momentum_scale", 0.0)), birth)
    if kind == "collider":
        from csm_ros.solver.contact.colliders import collider_from_spec

        return collider_from_spec(spec)
    raise ValueError(f"unknown interaction type {kind!r}")


class _Table:
    """Device arrays of one interaction kind with capacity doubling; `struct` is the Warp struct
    (kernels/tables.py) the kernels take, holding the arrays and the row count."""

    def __init__(self, device, struct_type):
        self.device, self.count, self.capacity = device, 0, 0
        self.struct = struct_type()
        self.fields = {name: var.type.dtype for name, var in struct_type.vars.items() if name != "count"}
        self._allocate(4)

    def _allocate(self, capacity: int) -> None:
        self.capacity = capacity
        for name, dtype in self.fields.items():
            arr = wp.zeros(capacity, dtype=dtype, device=self.device)
            setattr(self, name, arr)
            setattr(self.struct, name, arr)

    def upload(self, rows: dict[str, list]) -> bool:
        """Replace the contents; returns True when the arrays were reallocated."""
        n = len(next(iter(rows.values()))) if rows else 0
        grown = n > self.capacity
        if grown:
            self._allocate(max(4, 2 * n))
        self.count = n
        self.struct.count = n
        if n:
            for name, values in rows.items():
                dst = getattr(self, name)
                np_dtype = numpy_scalar(dst.dtype)
                wp.copy(dst, wp.array(np.asarray(values, np_dtype), dtype=dst.dtype, device="cpu"), count=n)
        return grown


class InteractionTables:
    """Packed device tables of a `Control` snapshot.

    grips (G): kind int, normal vec3, offset [m], speed [m/s or rad/s], axis vec3, center vec3 [m],
        start / end float [s] (alive while start <= t <= end).
    planes (P): normal vec3, offset float [m] at time `start`, velocity vec3 [m/s], start / end [s],
        skip_grip int (particles held by this grip ignore the plane; -1: none). Barrier planes
        first, then the back side of every moving grip (ALGORITHM.md 10.2).
    cylinders (Y): axis vec3, support vec3 [m], radius [m].
    projectiles (S): start vec3 [m], velocity vec3 [m/s], radius [m], scale [1], birth [s].
    """

    def __init__(self, device, precision=SINGLE):
        tables = precision.kernels("tables")
        self.grips = _Table(device, tables.GripTable)
        self.planes = _Table(device, tables.PlaneTable)
        self.cylinders = _Table(device, tables.CylinderTable)
        self.projectiles = _Table(device, tables.ProjectileTable)

    def upload(self, interactions: dict) -> bool:
        """Pack `interactions` (name -> object, in order). Returns True if any array was reallocated."""
        items = list(interactions.values())
        grips = [g for g in items if isinstance(g, Grip)]
        barriers = [p for p in items if isinstance(p, BarrierPlane)]
        cylinders = [c for c in items if isinstance(c, Cylinder)]
        projectiles = [p for p in items if isinstance(p, Projectile)]
        end = [min(g.birth + g.lifetime, 3.0e38) for g in grips]
        grown = self.grips.upload({
            "kind": [GRIP_KINDS[g.kind] for g in grips], "normal": [g.normal for g in grips],
            "offset": [g.offset for g in grips], "speed": [g.speed for g in grips], "axis": [g.axis for g in grips],
            "center": [g.center for g in grips], "start": [g.birth for g in grips], "end": end})
        planes = [(p.normal, float(p.normal @ p.point), p.velocity, p.birth, 3.0e38, -1) for p in barriers]
        planes += [(-g.normal, -g.offset, g.speed * g.normal, g.birth, e, k)
                   for k, (g, e) in enumerate(zip(grips, end)) if g.kind == "moving_plane"]
        cols = list(zip(*planes)) if planes else [[]] * 6
        grown |= self.planes.upload(dict(zip(("normal", "offset", "velocity", "start", "end", "skip_grip"), cols)))
        grown |= self.cylinders.upload({"axis": [c.axis for c in cylinders], "support": [c.support for c in cylinders],
                                        "radius": [c.radius for c in cylinders]})
        grown |= self.projectiles.upload({
            "start": [p.start for p in projectiles], "velocity": [p.velocity for p in projectiles],
            "radius": [p.radius for p in projectiles], "scale": [p.momentum_scale for p in projectiles],
            "birth": [p.birth for p in projectiles]})
        return grown

    @property
    def counts(self) -> tuple[int, int, int, int]:
        return self.grips.count, self.planes.count, self.cylinders.count, self.projectiles.count
