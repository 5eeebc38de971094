"""visualization_msgs markers -> plain shape records the viewer draws (no viser, no ROS
types in the result).

Supported marker types: SPHERE, CUBE and CYLINDER (everything `csm_node` publishes on
``fracture_markers``: fracture discs, barrier planes and grips, projectiles, cylinders);
actions ADD/MODIFY, DELETE and DELETEALL. Python work is per marker (a handful), never per
particle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from visualization_msgs.msg import Marker, MarkerArray

#: Marker type -> shape kind.
KINDS = {Marker.SPHERE: "sphere", Marker.CUBE: "box", Marker.CYLINDER: "cylinder"}


@dataclass(frozen=True)
class Shape:
    """One marker to draw.

    Attributes:
        key: ``"<ns>/<id>"``, the marker's identity (a new ADD with the same key replaces it).
        kind: ``sphere``, ``box`` or ``cylinder`` (axis along the local z axis).
        position: float64 [3] centre [m].
        wxyz: float64 [4] unit orientation quaternion, scalar first (viser's order).
        scale: float64 [3] full extents along the local axes [m] (Marker.scale).
        rgb: uint8 colour (red, green, blue).
        opacity: alpha in [0, 1].
        lifetime: seconds the shape is shown [s]; 0 shows it until deleted.
    """

    key: str
    kind: str
    position: np.ndarray
    wxyz: np.ndarray
    scale: np.ndarray
    rgb: tuple[int, int, int]
    opacity: float
    lifetime: float


@dataclass(frozen=True)
class Delete:
    """Remove the shape `key`, or every shape when `key` is None (DELETEALL)."""

    key: str | None


def marker_key(marker: Marker) -> str:
    return f"{marker.ns}/{marker.id}"


def marker_to_shape(marker: Marker) -> Shape:
    """The shape of an ADD/MODIFY marker; raises ValueError (with the reason) for an
    unsupported type or a non-finite pose, scale or colour."""
    if marker.type not in KINDS:
        raise ValueError(f"marker {marker_key(marker)}: type {marker.type} is not drawn "
                         "(only SPHERE, CUBE, CYLINDER)")
    p, q, s, c = marker.pose.position, marker.pose.orientation, marker.scale, marker.color
    position = np.array([p.x, p.y, p.z], np.float64)
    wxyz = np.array([q.w, q.x, q.y, q.z], np.float64)
    scale = np.array([s.x, s.y, s.z], np.float64)
    color = np.array([c.r, c.g, c.b, c.a], np.float64)
    if not all(np.isfinite(v).all() for v in (position, wxyz, scale, color)):
        raise ValueError(f"marker {marker_key(marker)}: non-finite pose, scale or colour")
    norm = float(np.linalg.norm(wxyz))
    wxyz = wxyz / norm if norm > 1e-12 else np.array([1.0, 0.0, 0.0, 0.0])  # RViz: all-zero is identity
    rgb = tuple(int(v) for v in np.round(np.clip(color[:3], 0.0, 1.0) * 255.0))
    lifetime = float(marker.lifetime.sec) + 1e-9 * float(marker.lifetime.nanosec)
    return Shape(marker_key(marker), KINDS[marker.type], position, wxyz, np.abs(scale), rgb,
                 float(np.clip(color[3], 0.0, 1.0)), max(lifetime, 0.0))


def marker_actions(msg: MarkerArray) -> tuple[list[Shape | Delete], list[str]]:
    """What a MarkerArray asks for, in order, and the reasons of the markers left out."""
    actions: list[Shape | Delete] = []
    rejected: list[str] = []
    for m in msg.markers:
        if m.action == Marker.DELETEALL:
            actions.append(Delete(None))
        elif m.action == Marker.DELETE:
            actions.append(Delete(marker_key(m)))
        elif m.action == Marker.ADD:  # MODIFY has the same value as ADD
            try:
                actions.append(marker_to_shape(m))
            except ValueError as e:
                rejected.append(str(e))
        else:
            rejected.append(f"marker {marker_key(m)}: unknown action {m.action}")
    return actions, rejected


def is_expired(lifetime: float, born: float, now: float) -> bool:
    """Whether a shape of `lifetime` [s] (0 = forever) shown at `born` is over at `now` [s]."""
    return lifetime > 0.0 and now - born >= lifetime
