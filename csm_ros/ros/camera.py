"""The virtual depth camera on ROS: sensor_msgs/Image + CameraInfo (+ an organized PointCloud2).

Topics (relative, so namespaces and remapping apply; the names of depth_image_proc's inputs):

- ``camera/depth/image`` (sensor_msgs/Image, encoding ``32FC1``: float32 depth [m] along the
  optical z axis, NaN where no particle was hit, REP 118),
- ``camera/depth/camera_info`` (sensor_msgs/CameraInfo, ``plumb_bob`` with zero distortion,
  K = [fx 0 cx; 0 fy cy; 0 0 1], P = [K | 0], R = identity), with the same header,
- ``camera/depth/points`` (sensor_msgs/PointCloud2, with ``camera.organized_cloud``: height x
  width points x, y, z FLOAT32 [m] in the optical frame, NaN for empty pixels, not dense).

All three carry ``camera.frame_id`` (the optical frame) and the simulation time of the step
they show. The image is rendered on the simulation's device (`csm_ros.solver.sensors.depth`)
on the simulation thread after a step, at ``camera.rate`` images per second of simulated time;
on CUDA it comes over in an asynchronous copy into pinned memory.
"""

from __future__ import annotations

import array

import numpy as np
from geometry_msgs.msg import TransformStamped
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from std_msgs.msg import Header

from csm_ros.runner.pacing import SimTimeGate
from csm_ros.ros.pointcloud import packed_points_to_cloud
from csm_ros.solver.sensors.depth import CameraSpec, DepthCamera, DepthFrame

#: Topic names (relative).
IMAGE_TOPIC = "camera/depth/image"
INFO_TOPIC = "camera/depth/camera_info"
POINTS_TOPIC = "camera/depth/points"
#: Parameters whose change gives the camera a new `CameraSpec`.
SPEC_PARAMS = ("camera.width", "camera.height", "camera.fx", "camera.fy", "camera.cx", "camera.cy",
               "camera.position", "camera.orientation", "camera.near", "camera.far")


def depth_image_msg(header: Header, depth: np.ndarray) -> Image:
    """A 32FC1 Image of a float32 [height, width] depth image [m] (little-endian, no padding)."""
    depth = np.ascontiguousarray(depth, "<f4")
    h, w = depth.shape
    msg = Image()
    msg.header = header
    msg.height, msg.width = int(h), int(w)
    msg.encoding = "32FC1"
    msg.is_bigendian = 0
    msg.step = 4 * int(w)
    buf = array.array("B")
    buf.frombytes(depth.tobytes())
    msg.data = buf
    return msg


def camera_info_msg(header: Header, spec: CameraSpec) -> CameraInfo:
    """The CameraInfo of `spec`: plumb_bob with zero distortion, no binning, full-image ROI."""
    msg = CameraInfo()
    msg.header = header
    msg.height, msg.width = int(spec.height), int(spec.width)
    msg.distortion_model = "plumb_bob"
    msg.d = [0.0] * 5
    fx, fy, cx, cy = float(spec.fx), float(spec.fy), float(spec.cx), float(spec.cy)
    msg.k = [fx, 0.0, cx, 0.0, fy, cy, 0.0, 0.0, 1.0]
    msg.r = [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0]
    msg.p = [fx, 0.0, cx, 0.0, 0.0, fy, cy, 0.0, 0.0, 0.0, 1.0, 0.0]
    return msg


def organized_cloud_msg(header: Header, points: np.ndarray) -> PointCloud2:
    """An organized PointCloud2 (height x width, x y z FLOAT32, not dense) of float32 [height,
    width, 3] points [m], NaN where empty."""
    h, w, _ = points.shape
    data = np.ascontiguousarray(points, "<f4").reshape(-1).view(np.uint8)
    return packed_points_to_cloud(header, data, h * w, "xyz", width=w, dense=False) if h * w else \
        packed_points_to_cloud(header, b"", 0, "xyz")


def camera_transform(p) -> TransformStamped:
    """The static transform output.frame_id -> camera.frame_id of the camera's pose
    (``camera.position``, ``camera.orientation`` normalised) for /tf_static."""
    msg = TransformStamped()
    msg.header.frame_id = str(p.output_frame_id).lstrip("/")
    msg.child_frame_id = str(p.camera_frame_id).lstrip("/")
    t = msg.transform.translation
    t.x, t.y, t.z = (float(v) for v in p.camera_position)
    q = np.asarray(p.camera_orientation, np.float64)
    r = msg.transform.rotation
    r.x, r.y, r.z, r.w = (float(v) for v in q / np.linalg.norm(q))
    return msg


class CameraOutput:
    """The camera's publishers, its `DepthCamera` and its rate (the node's part of the camera).

    `begin(sim)` renders and starts the copy when an image is due and somebody subscribes;
    `finish(header)` publishes what `begin` started (image, camera_info, organized cloud)."""

    def __init__(self, node, qos):
        self._image_pub = node.create_publisher(Image, IMAGE_TOPIC, qos)
        self._info_pub = node.create_publisher(CameraInfo, INFO_TOPIC, qos)
        self._points_pub = node.create_publisher(PointCloud2, POINTS_TOPIC, qos)
        self._camera: DepthCamera | None = None
        self._gate = SimTimeGate()
        self._pending = None
        self.images_published = 0

    def _subscribed(self, organized: bool) -> bool:
        return (self._image_pub.get_subscription_count() + self._info_pub.get_subscription_count() > 0
                or (organized and self._points_pub.get_subscription_count() > 0))

    def begin(self, sim, *, force: bool = False) -> None:
        """Render `sim`'s particles if the camera is on, subscribed and due (`force`: due now)."""
        p = sim.params
        self._pending = None
        if not p.camera_enabled:
            return
        organized = bool(p.camera_organized_cloud)
        if not self._subscribed(organized):
            return
        if not self._gate.due(sim.time, float(p.camera_rate)) and not force:
            return
        spec = CameraSpec.from_params(p)
        if self._camera is None:
            self._camera = DepthCamera(spec)
        elif self._camera.spec != spec:
            self._camera.set_spec(spec)
        self._camera.begin(sim, organized=organized)
        self._pending = (spec, organized)

    def finish(self, header: Header) -> DepthFrame | None:
        """Publish the image `begin` rendered (header: the simulation's stamp; frame_id is
        replaced by ``camera.frame_id`` given as `header.frame_id`); the frame, or None."""
        if self._pending is None:
            return None
        spec, organized = self._pending
        self._pending = None
        frame = self._camera.finish()
        self._image_pub.publish(depth_image_msg(header, frame.depth))
        self._info_pub.publish(camera_info_msg(header, spec))
        if organized and frame.points is not None:
            self._points_pub.publish(organized_cloud_msg(header, frame.points))
        self.images_published += 1
        return frame

    def discard(self) -> None:
        """Drop what `begin` started without publishing it (a step that failed)."""
        if self._pending is not None:
            self._pending = None
            self._camera.finish()

    def restart(self) -> None:
        """After a reset or a reload: the next step's image is due at once."""
        self._gate.restart()

