"""visualization_msgs markers for RViz: fracture planes, barrier planes and projectiles.

Namespaces: ``fractures`` (a thin disc at each fracture, oriented by its plane normal, with a
lifetime), ``planes`` (a large thin square per barrier plane), ``projectiles`` (a sphere per
projectile). Python work here is per marker (a handful), never per particle.
"""

from __future__ import annotations

import math
from typing import Iterable, Sequence

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import Point, Quaternion
from std_msgs.msg import ColorRGBA, Header
from visualization_msgs.msg import Marker, MarkerArray

NS_FRACTURES = "fractures"
NS_PLANES = "planes"
NS_PROJECTILES = "projectiles"
NS_CYLINDERS = "cylinders"


def quaternion_from_z(normal: Sequence[float]) -> Quaternion:
    """Shortest rotation taking the z axis to `normal` (need not be unit length)."""
    n = np.asarray(normal, dtype=np.float64)
    norm = np.linalg.norm(n)
    if not np.isfinite(norm) or norm < 1e-12:
        return Quaternion(x=0.0, y=0.0, z=0.0, w=1.0)
    n = n / norm
    d = float(n[2])  # dot(z, n)
    if d < -1.0 + 1e-9:  # opposite: half turn about x
        return Quaternion(x=1.0, y=0.0, z=0.0, w=0.0)
    axis = np.array([-n[1], n[0], 0.0])  # z x n
    w = 1.0 + d
    q = np.array([axis[0], axis[1], axis[2], w])
    q /= np.linalg.norm(q)
    return Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3]))


def _point(p: Sequence[float]) -> Point:
    return Point(x=float(p[0]), y=float(p[1]), z=float(p[2]))


def _duration(seconds: float) -> Duration:
    sec = int(math.floor(seconds))
    return Duration(sec=sec, nanosec=int(round((seconds - sec) * 1e9)) % 1_000_000_000)


def _marker(header: Header, ns: str, marker_id: int, kind: int, rgba) -> Marker:
    m = Marker()
    m.header = header
    m.ns = ns
    m.id = int(marker_id)
    m.type = kind
    m.action = Marker.ADD
    m.color = ColorRGBA(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))
    return m


def fracture_marker(header: Header, marker_id: int, location, normal, *, size: float = 0.1,
                    lifetime: float = 2.0) -> Marker:
    """A thin red disc of diameter `size` [m] in the fracture plane, shown `lifetime` [s]."""
    m = _marker(header, NS_FRACTURES, marker_id, Marker.CYLINDER, (0.9, 0.1, 0.1, 0.8))
    m.pose.position = _point(location)
    m.pose.orientation = quaternion_from_z(normal)
    m.scale.x = m.scale.y = float(size)
    m.scale.z = float(size) * 0.02
    m.lifetime = _duration(lifetime)
    return m


def plane_marker(header: Header, marker_id: int, point, normal, *, size: float = 2.0,
                 name: str = "") -> Marker:
    """A translucent `size` x `size` [m] square in a barrier plane through `point`."""
    m = _marker(header, NS_PLANES, marker_id, Marker.CUBE, (0.6, 0.6, 0.7, 0.35))
    m.pose.position = _point(point)
    m.pose.orientation = quaternion_from_z(normal)
    m.scale.x = m.scale.y = float(size)
    m.scale.z = float(size) * 0.002
    m.text = name
    return m


def projectile_marker(header: Header, marker_id: int, center, radius: float) -> Marker:
    """A sphere of `radius` [m] at `center`."""
    m = _marker(header, NS_PROJECTILES, marker_id, Marker.SPHERE, (0.95, 0.75, 0.1, 0.9))
    m.pose.position = _point(center)
    m.pose.orientation.w = 1.0
    m.scale.x = m.scale.y = m.scale.z = 2.0 * float(radius)
    return m


def cylinder_marker(header: Header, marker_id: int, support, axis, radius: float, *, length: float = 2.0) -> Marker:
    """A cylinder obstacle of `radius` [m] around the line through `support` along `axis`,
    drawn `length` [m] long."""
    m = _marker(header, NS_CYLINDERS, marker_id, Marker.CYLINDER, (0.5, 0.7, 0.9, 0.5))
    m.pose.position = _point(support)
    m.pose.orientation = quaternion_from_z(axis)
    m.scale.x = m.scale.y = 2.0 * float(radius)
    m.scale.z = float(length)
    return m


def delete_all(header: Header) -> Marker:
    """A DELETEALL marker (clears every marker of this publisher, e.g. after a reset)."""
    m = Marker()
    m.header = header
    m.action = Marker.DELETEALL
    return m


def fracture_markers(header: Header, events: Iterable, *, first_id: int = 0, size: float = 0.1,
                     lifetime: float = 2.0) -> list[Marker]:
    """One `fracture_marker` per event (objects with location and normal), ids from `first_id`."""
    return [fracture_marker(header, first_id + i, e.location, e.normal, size=size, lifetime=lifetime)
            for i, e in enumerate(events)]


def marker_array(markers: Iterable[Marker]) -> MarkerArray:
    out = MarkerArray()
    out.markers = list(markers)
    return out
