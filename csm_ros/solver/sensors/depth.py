"""The virtual depth camera: a depth image of the particles, rendered on the simulation's device.

    from csm_ros.solver.sensors.depth import CameraSpec, DepthCamera

    camera = DepthCamera(CameraSpec.from_params(sim.params))
    camera.begin(sim)                 # launches on sim's device, starts the copy to the host
    frame = camera.finish()           # frame.depth: float32 [height, width] [m], NaN where empty

Every particle is a sphere of its collision radius (``state.topology.particle_radius``); a
pixel holds the depth (optical z [m], as REP 118 depth images do) of the nearest sphere surface
along its ray (`kernels/depth.py`: three launches, no host read-back). The camera's pose is that
of its *optical frame* in the simulation frame: `position` [m] and the unit quaternion
`orientation` (x, y, z, w) whose rotation takes optical-frame vectors into the simulation frame;
optical axes z forward, x right, y down. The quaternion (1, 0, 0, 0) (half a turn about x) looks
along the simulation frame's -z with its y axis up in the image.

On CUDA the image (and the organized cloud) come over in asynchronous copies into pinned host
buffers, enqueued on the device's stream behind the step, with an event `finish` waits on; on the
CPU the device arrays are read in place. CPU launches go through `host_threads.launch`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import warp as wp

from csm_ros.solver.data.precision import SINGLE, precision_of
from csm_ros.solver.step import host_threads


def quaternion_matrix(q) -> np.ndarray:
    """float64 [3, 3] rotation of the quaternion q = (x, y, z, w) (normalised here; a zero
    quaternion raises ValueError). Its columns are the rotated frame's axes."""
    x, y, z, w = (float(v) for v in q)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 1e-12 or not math.isfinite(n):
        raise ValueError(f"orientation {tuple(q)} is not a rotation (zero or non-finite quaternion)")
    x, y, z, w = x / n, y / n, z / n, w / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


@dataclass(frozen=True)
class CameraSpec:
    """A pinhole camera (plumb_bob model, zero distortion).

    Attributes:
        width, height: image size [px].
        fx, fy: focal lengths [px]; cx, cy: principal point [px] (pixel centres at integers).
        position: optical centre in the simulation frame [m], shape [3].
        orientation: unit quaternion (x, y, z, w) of the optical frame in the simulation frame.
        near, far: depths kept [m] (near < far).
    """

    width: int = 320
    height: int = 240
    fx: float = 300.0
    fy: float = 300.0
    cx: float = 159.5
    cy: float = 119.5
    position: tuple = (0.0, 0.5, 3.0)
    orientation: tuple = (1.0, 0.0, 0.0, 0.0)
    near: float = 0.05
    far: float = 100.0

    def __post_init__(self):
        if not (int(self.width) >= 1 and int(self.height) >= 1):
            raise ValueError(f"camera size {self.width} x {self.height}: both must be at least 1 pixel")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths fx = {self.fx}, fy = {self.fy} must be positive [px]")
        if not (0 < self.near < self.far and math.isfinite(self.far)):
            raise ValueError(f"near = {self.near} m and far = {self.far} m: need 0 < near < far < inf")
        quaternion_matrix(self.orientation)  # raises for a zero quaternion

    @classmethod
    def from_params(cls, params) -> "CameraSpec":
        """The camera of the ``camera.*`` parameters of a `SimParams`."""
        return cls(width=int(params.camera_width), height=int(params.camera_height), fx=float(params.camera_fx),
                   fy=float(params.camera_fy), cx=float(params.camera_cx), cy=float(params.camera_cy),
                   position=tuple(float(v) for v in params.camera_position),
                   orientation=tuple(float(v) for v in params.camera_orientation),
                   near=float(params.camera_near), far=float(params.camera_far))

    def world_to_optical(self) -> np.ndarray:
        """float64 [3, 3]: c = R (p - position) takes a simulation-frame point p into the optical frame."""
        return quaternion_matrix(self.orientation).T


@dataclass
class DepthFrame:
    """One rendered image: `depth` float32 [height, width] [m] (NaN where nothing was hit);
    `points` float32 [height, width, 3] [m] the surface points in the optical frame (NaN where
    empty), or None when not asked for."""

    depth: np.ndarray
    points: np.ndarray | None


class DepthCamera:
    """Renders particles into a depth image on their device (module docstring)."""

    def __init__(self, spec: CameraSpec):
        self.spec = spec
        self._device = None
        self._precision = None
        self._pending: tuple | None = None

    def _ensure(self, device, precision) -> None:
        s = self.spec
        pixels = int(s.width) * int(s.height)
        if (self._device == device and self._precision is precision and self._keys.shape[0] == pixels):
            return
        self._device, self._precision = device, precision
        self._k = precision.kernels("depth")
        self._keys = wp.empty(pixels, dtype=int, device=device)
        self._depth = wp.empty(pixels, dtype=precision.real, device=device)
        self._points = wp.empty(pixels, dtype=precision.vec3, device=device)
        self._no_points = wp.empty(0, dtype=precision.vec3, device=device)
        self._host = None
        if wp.get_device(device).is_cuda:
            self._host = (wp.empty(pixels, dtype=precision.real, device="cpu", pinned=True),
                          wp.empty(pixels, dtype=precision.vec3, device="cpu", pinned=True))
            self._event = wp.Event(device)

    def set_spec(self, spec: CameraSpec) -> None:
        """A new pose or new intrinsics (buffers are reallocated only when the size changes)."""
        self.spec = spec

    def _camera(self):
        s, k = self.spec, self._k
        cam = k.PinholeCamera()
        m = self._precision.mat33
        cam.rotation = m(*self.spec.world_to_optical().reshape(-1).tolist())
        cam.position = self._precision.vec3(*[float(v) for v in s.position])
        cam.fx, cam.fy, cam.cx, cam.cy = float(s.fx), float(s.fy), float(s.cx), float(s.cy)
        cam.width, cam.height = int(s.width), int(s.height)
        cam.near, cam.far = float(s.near), float(s.far)
        return cam

    def render(self, positions: wp.array, radius: wp.array, active: wp.array, *, organized: bool = False,
               precision=SINGLE) -> None:
        """Render on the arrays' device: `positions` vec3 [>= N] [m], `radius` [>= N] [m] and
        `active` int [>= 1] (element 0: the live count N, read on the device). Launches only."""
        device = positions.device
        self._ensure(device, precision)
        cam = self._camera()
        k, pixels = self._k, self._keys.shape[0]
        host_threads.launch(k.depth_clear, dim=pixels, outputs=[self._keys], device=device)
        if positions.shape[0]:
            host_threads.launch(k.depth_splat, dim=positions.shape[0], inputs=[cam, radius, active, positions],
                                outputs=[self._keys], device=device)
        host_threads.launch(k.depth_resolve, dim=pixels, inputs=[cam, self._keys],
                            outputs=[self._depth, self._points if organized else self._no_points], device=device)

    def begin(self, sim, *, organized: bool = False) -> None:
        """Render `sim`'s live particles and start the copy of the image to the host."""
        t = sim.state.topology
        self.begin_arrays(sim.state.particle_q, t.particle_radius, t.active, organized=organized,
                          precision=sim.model.precision)

    def begin_arrays(self, positions, radius, active, *, organized: bool = False, precision=SINGLE) -> None:
        """`begin` for explicit arrays (those of `render`)."""
        self.render(positions, radius, active, organized=organized, precision=precision)
        if self._host is None:
            self._pending = (self._depth, self._points if organized else None)
            return
        depth, points = self._host
        wp.copy(depth, self._depth)
        if organized:
            wp.copy(points, self._points)
        wp.get_device(self._device).stream.record_event(self._event)
        self._pending = (depth, points if organized else None)

    def finish(self) -> DepthFrame:
        """Wait for the copies of `begin`: the `DepthFrame` (arrays valid until the next begin)."""
        if self._pending is None:
            raise RuntimeError("finish() without begin()")
        depth, points = self._pending
        self._pending = None
        if self._host is not None:
            wp.synchronize_event(self._event)
        h, w = int(self.spec.height), int(self.spec.width)
        d = depth.numpy().reshape(h, w)
        pts = points.numpy().reshape(h, w, 3) if points is not None else None
        if d.dtype != np.float32:  # (float64 precision)
            d = d.astype(np.float32)
            pts = pts.astype(np.float32) if pts is not None else None
        return DepthFrame(d, pts)


def render_depth(positions: np.ndarray, radius, spec: CameraSpec, *, device: str = "cpu",
                 organized: bool = False, precision: str = "float32") -> DepthFrame:
    """Render host particles (positions [N, 3] [m], radius scalar or [N] [m]) once on `device`:
    the `DepthFrame` (for tests and one-off pictures; the node keeps a `DepthCamera`)."""
    prec = precision_of(precision)
    positions = np.asarray(positions, prec.np_real).reshape(-1, 3)
    n = len(positions)
    radius = np.broadcast_to(np.asarray(radius, prec.np_real), (n,)).copy()
    x = wp.array(positions, dtype=prec.vec3, device=device)
    r = wp.array(radius, dtype=prec.real, device=device)
    active = wp.array([n, 0, 0], dtype=int, device=device)
    camera = DepthCamera(spec)
    camera.begin_arrays(x, r, active, organized=organized, precision=prec)
    frame = camera.finish()
    return DepthFrame(frame.depth.copy(), None if frame.points is None else frame.points.copy())
