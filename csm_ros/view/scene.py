"""The viser scene of `csm_view`, kept in step with the stream.

Scene tree: ``/body`` (the `points` cloud, coloured by fragment), ``/fractures`` (spheres at
recent fracture locations, `FRACTURE_RGB`, shown `fracture_lifetime` seconds), ``/markers/<ns>/<id>``
(the ``fracture_markers`` shapes, each for its marker lifetime). Every method is called from
the viewer's executor thread, except `frame`, which the page's "Frame body" button also calls
from viser's thread (it only reads the latest cloud and moves cameras).
"""

from __future__ import annotations

import time
from typing import Callable, Sequence

import numpy as np
import trimesh

from csm_ros.view.colors import FRACTURE_RGB
from csm_ros.view.shapes import Delete, Shape, is_expired

#: Scene up directions (`--up`) and their unit vectors.
UP_AXES = {f"{sign}{axis}": (1.0 if sign == "+" else -1.0) * np.eye(3)[i]
           for i, axis in enumerate("xyz") for sign in "+-"}
#: Vertical field of view of viser's camera [rad].
FOV = np.deg2rad(75.0)
#: A fracture location is a sphere of this many times the body's point size in radius (it
#: lies inside the body, so it must stick out of it to be seen).
FRACTURE_RADIUS_SCALE = 2.5
#: Unit sphere mesh of the fracture locations: vertices float32 [V, 3], faces int32 [F, 3].
_SPHERE = trimesh.creation.icosphere(subdivisions=2, radius=1.0)
_SPHERE_VERTICES = np.asarray(_SPHERE.vertices, np.float32)
_SPHERE_FACES = np.asarray(_SPHERE.faces, np.int32)


def point_size_for(xyz: np.ndarray) -> float:
    """Point size [m] for a cloud float [N, 3] [m]: the mean spacing of N points filling its
    bounding box, (volume / N)^(1/3), each side at least 1 % of the longest (flat bodies)."""
    xyz = np.asarray(xyz, np.float64)
    if len(xyz) == 0:
        return 0.05
    sides = xyz.max(axis=0) - xyz.min(axis=0)
    longest = float(sides.max())
    if not np.isfinite(longest) or longest <= 0.0:
        return 0.05
    sides = np.maximum(sides, 0.01 * longest)
    return float(np.cbrt(np.prod(sides) / len(xyz)))


def camera_for(xyz: np.ndarray, up: str = "+y") -> tuple[np.ndarray, np.ndarray]:
    """Camera position and look-at point [m] (float64 [3] each) that frame a cloud float
    [N, 3]: looking at its bounding-box centre from the front, slightly above and to the side,
    far enough that its bounding sphere fits the field of view."""
    xyz = np.asarray(xyz, np.float64)
    if len(xyz) == 0:
        return np.array([3.0, 3.0, 3.0]), np.zeros(3)
    lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    centre = 0.5 * (lo + hi)
    radius = max(0.5 * float(np.linalg.norm(hi - lo)), 1e-3)
    u = UP_AXES[up]
    axis = int(np.argmax(np.abs(u)))
    front = np.eye(3)[(axis + 1) % 3]
    side = np.cross(u, front)
    direction = front + 0.35 * u + 0.35 * side
    direction /= np.linalg.norm(direction)
    distance = 1.3 * radius / np.tan(0.5 * FOV)
    return centre + distance * direction, centre


class ViewScene:
    """The scene of one viser server (see the module docstring).

    Args:
        server: a `viser.ViserServer`.
        up: scene up direction, a key of `UP_AXES` (the node's default gravity points -y).
        point_size: point size [m]; None estimates it from the first cloud (`point_size_for`).
        fracture_lifetime: how long a fracture location is shown [s].
        clock: monotonic time source [s] (tests pass their own).
    """

    def __init__(self, server, *, up: str = "+y", point_size: float | None = None,
                 fracture_lifetime: float = 2.0, clock: Callable[[], float] = time.monotonic):
        self.server = server
        self.up = up
        self.point_size = point_size
        self.fracture_lifetime = float(fracture_lifetime)
        self._clock = clock
        self._body = None
        self._latest_xyz = np.zeros((0, 3), np.float32)
        self._framed = False
        self._fracture_xyz = np.zeros((0, 3), np.float32)
        self._fracture_born = np.zeros(0, np.float64)
        self._fracture_handle = None
        self._shapes: dict[str, tuple[object, float, float]] = {}  # key -> (handle, born, lifetime)
        self.clouds_shown = 0
        server.scene.set_up_direction(up)
        server.scene.configure_fog(0.0, 1.0, enabled=False)  # fragment colours exactly as published

    # -- the body ---------------------------------------------------------------------------------
    def show_points(self, xyz: np.ndarray, colors: np.ndarray) -> None:
        """Replace the body cloud: positions float32 [N, 3] [m], colours uint8 [N, 3]."""
        if self.point_size is None and len(xyz):
            self.point_size = point_size_for(xyz)
        body = self._body
        if body is not None and len(body.points) == len(xyz):
            with self.server.atomic():  # positions and colours reach the browser together
                body.points = xyz
                body.colors = colors
        else:  # first cloud, or particles were removed: a new node (viser fades it in)
            self._body = self.server.scene.add_point_cloud(
                "/body", xyz, colors, point_size=self.point_size or 0.05, point_shading="flat",
                precision="float32")
        self._latest_xyz = xyz
        self.clouds_shown += 1
        if not self._framed and len(xyz):
            self.frame()

    def frame(self) -> None:
        """Point the initial camera (and every connected browser's) at the latest cloud."""
        position, look_at = camera_for(self._latest_xyz, self.up)
        self.server.initial_camera.look_at = look_at
        self.server.initial_camera.position = position
        for client in self.server.get_clients().values():
            client.camera.look_at = look_at
            client.camera.position = position
        self._framed = True

    # -- fractures --------------------------------------------------------------------------------
    def add_fractures(self, locations: np.ndarray) -> None:
        """Show fracture locations float32 [M, 3] [m] for `fracture_lifetime` seconds."""
        if len(locations) == 0:
            return
        self._fracture_xyz = np.concatenate([self._fracture_xyz, np.asarray(locations, np.float32)])
        self._fracture_born = np.concatenate([self._fracture_born, np.full(len(locations), self._clock())])
        self._draw_fractures()

    @property
    def fracture_count(self) -> int:
        """Fracture locations shown now."""
        return len(self._fracture_xyz)

    def _draw_fractures(self) -> None:
        if len(self._fracture_xyz) == 0:
            if self._fracture_handle is not None:
                self._fracture_handle.remove()
                self._fracture_handle = None
            return
        k = len(self._fracture_xyz)
        wxyz = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (k, 1))
        radius = np.full(k, FRACTURE_RADIUS_SCALE * (self.point_size or 0.05), np.float32)
        self._fracture_handle = self.server.scene.add_batched_meshes_simple(
            "/fractures", _SPHERE_VERTICES, _SPHERE_FACES, wxyz, self._fracture_xyz, batched_scales=radius,
            batched_colors=FRACTURE_RGB, cast_shadow=False, receive_shadow=False)

    # -- markers ----------------------------------------------------------------------------------
    def apply(self, actions: Sequence[Shape | Delete]) -> None:
        """Add, replace and delete marker shapes (`csm_ros.view.shapes.marker_actions`)."""
        now = self._clock()
        for action in actions:
            if isinstance(action, Delete):
                keys = list(self._shapes) if action.key is None else [action.key]
                for key in keys:
                    self._remove_shape(key)
            else:
                self._shapes[action.key] = (self._add_shape(action), now, action.lifetime)

    @property
    def shape_keys(self) -> list[str]:
        """Keys (``ns/id``) of the marker shapes shown now."""
        return sorted(self._shapes)

    def _add_shape(self, shape: Shape):
        scene = self.server.scene
        name = "/markers/" + shape.key.replace(" ", "_")
        common = dict(color=shape.rgb, opacity=None if shape.opacity >= 1.0 else shape.opacity,
                      wxyz=shape.wxyz, position=shape.position)
        sx, sy, sz = (float(v) for v in shape.scale)
        if shape.kind == "box":
            return scene.add_box(name, dimensions=(sx, sy, sz), **common)
        if shape.kind == "sphere":
            return scene.add_icosphere(name, radius=0.5, scale=(sx, sy, sz), **common)
        return scene.add_cylinder(name, radius=0.5, height=1.0, scale=(sx, sy, sz), **common)

    def _remove_shape(self, key: str) -> None:
        entry = self._shapes.pop(key, None)
        if entry is not None:
            entry[0].remove()

    # -- time -------------------------------------------------------------------------------------
    def expire(self) -> None:
        """Remove fracture locations and marker shapes whose lifetime is over."""
        now = self._clock()
        for key, (_, born, lifetime) in list(self._shapes.items()):
            if is_expired(lifetime, born, now):
                self._remove_shape(key)
        if len(self._fracture_born):
            keep = now - self._fracture_born < self.fracture_lifetime
            if not keep.all():
                self._fracture_xyz, self._fracture_born = self._fracture_xyz[keep], self._fracture_born[keep]
                self._draw_fractures()
