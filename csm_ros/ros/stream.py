"""The per-step topics of `csm_node`: ``points``, ``fracture_events``, ``fracture_markers``,
``/clock``, the depth camera's (`csm_ros.ros.camera`) and the static frames on ``/tf_static``.

`StreamPublishers` is the runner's `Outputs` (`csm_ros.runner.runner`): every method runs on the
simulation thread, between steps, so it may read the simulation; nothing here runs on the
executor thread except `points_subscribers` and `clouds_published` (plain reads).
"""

from __future__ import annotations

import time

import numpy as np
from builtin_interfaces.msg import Time
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from csm_ros.ros import frames
from csm_ros.ros import markers as mk
from csm_ros.ros.camera import CameraOutput, camera_transform
from csm_ros.ros.pointcloud import (FRAGMENT_PALETTE, POINT_LAYOUTS, fracture_events_to_cloud, narrow_points,
                                    packed_points_to_cloud)
from csm_ros.ros.staging import CloudStaging
from csm_ros.runner.arrivals import Arrivals
from csm_ros.runner.pacing import SimTimeGate
from csm_ros.solver.commands.interactions import BarrierPlane, Cylinder, Grip, Projectile
from csm_ros.solver.sensors.surface import SurfaceSelector

#: QoS of /clock and /diagnostics. The streamed topics take theirs from the parameters
#: (`output.points_*`: reliable, keep-last 2; `output.events_*`: reliable, keep-last 100, so a
#: burst of fractures is kept), the command subscriptions reliable, keep-last `commands.queue_depth`.
DEFAULT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
#: Parameters of the static transform of the simulation frame.
FRAME_PARAMS = {"output.frame_id", "output.parent_frame_id", "output.frame_translation", "output.frame_rotation",
                "camera.enabled", "camera.position", "camera.orientation", "camera.frame_id"}
#: Moving projectile and plane markers are refreshed at most this often [s, wall] ...
MARKER_PERIOD = 0.1
#: ... and all scene markers at least this often (late RViz subscribers see them too) [s, wall].
MARKER_REFRESH = 1.0


def qos_profile(reliability: str, depth: int, latched: bool = False) -> QoSProfile:
    """A keep-last QoS; `reliability` is ``"reliable"`` or ``"best_effort"``; `latched`:
    transient-local (late subscribers get the last `depth` messages), else volatile."""
    policy = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), reliability=policy,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


#: The ``sensor_data`` preset (``output.points_qos``, ``camera.qos``): best effort, keep last 5,
#: volatile (rclpy's qos_profile_sensor_data).
SENSOR_DATA_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.BEST_EFFORT,
                             durability=DurabilityPolicy.VOLATILE)


def points_qos(p) -> QoSProfile:
    """QoS of ``points``: the ``sensor_data`` preset, or the ``output.points_*`` settings."""
    if p.output_points_qos == "sensor_data":
        return SENSOR_DATA_QOS
    return qos_profile(p.output_points_reliability, p.output_points_depth, bool(p.output_points_latched))


def camera_qos(p) -> QoSProfile:
    """QoS of the camera topics: ``sensor_data``, or reliable, keep last 2, volatile."""
    return SENSOR_DATA_QOS if p.camera_qos == "sensor_data" else qos_profile("reliable", 2)


def stamp(t: float) -> Time:
    """builtin_interfaces/Time of a simulated time `t` [s] (t >= 0)."""
    ns = int(round(max(t, 0.0) * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


class StreamPublishers:
    """The runner's outputs on a node (`node`: the `CsmNode`; `params`: the start-up `SimParams`,
    which choose the QoS)."""

    def __init__(self, node, params):
        self.node = node
        p = params
        self._points_pub = node.create_publisher(PointCloud2, "points", points_qos(p))
        self._points_gate = SimTimeGate()  # output.points_rate
        self._surface = SurfaceSelector()  # output.points_surface_only
        self.camera = CameraOutput(node, camera_qos(p))
        self._events_pub = node.create_publisher(
            PointCloud2, "fracture_events", qos_profile(p.output_events_reliability, p.output_events_depth))
        self.markers_pub = node.create_publisher(
            MarkerArray, "fracture_markers", qos_profile(p.output_events_reliability, p.output_events_depth,
                                                         bool(p.output_markers_latched)))
        self._clock_pub = None  # created while output.publish_clock is on (`_clock_publisher`)
        self._staging = CloudStaging(FRAGMENT_PALETTE)  # the cloud packed on the device, one copy
        self._cloud_msg = None  # the points message, made once and filled again every cloud
        self._marker_ids = {mk.NS_PLANES: 0, mk.NS_PROJECTILES: 0, mk.NS_CYLINDERS: 0}
        self._fracture_marker_id = 0
        self._arriving = Arrivals()  # step reports whose fractures are not published yet
        self._last_marker_wall = 0.0
        self._last_control_version = -1
        self._marker_subscribers = 0
        self._extent = (None, 1.0)
        self.clouds_published = 0
        self._tf = frames.tf_support(node)
        if self._tf is None:
            node.get_logger().info(
                "tf2_ros is not importable (no tf2 wheels on the pip path): commands are taken only in "
                f"'{p.output_frame_id}' or with an empty frame_id (no tf lookup), and no static transform "
                "is published")
        self.publish_frame(p)

    @property
    def tf(self):
        """The tf support (`frames.tf_support`) or None without tf2_ros."""
        return self._tf

    def points_subscribers(self) -> int:
        return self._points_pub.get_subscription_count()

    # -- Outputs ----------------------------------------------------------------------------------
    def restarted(self, sim) -> None:
        self._last_control_version = -1
        self._points_gate.restart()
        self._surface.invalidate()
        self.camera.restart()
        self._fracture_marker_id = 0
        self._arriving.clear()
        if self.markers_pub.get_subscription_count() > 0:
            self.markers_pub.publish(mk.marker_array([mk.delete_all(self.header(sim))]))
        self._marker_ids = {mk.NS_PLANES: 0, mk.NS_PROJECTILES: 0, mk.NS_CYLINDERS: 0}
        self._publish_state(sim, first=True)

    def before_step(self, sim, t_end: float) -> None:
        # /clock for the step's end time goes out before the step runs: the step's cloud follows it
        # by the step's computation, so a subscriber seldom finds both waiting at once (rclpy's
        # executor then takes them in the order the subscriptions were created).
        self._publish_clock(sim, t_end)
        self.node.colliders.check()

    def after_step(self, sim, report) -> None:
        self.node.colliders.publish(sim)
        self._publish_state(sim, report=report)

    def paused(self, sim) -> None:
        self._publish_state(sim, again=True)  # the paused state for late subscribers

    def params_changed(self, sim, changes) -> None:
        if "output.frame_id" in changes:
            self._last_control_version = -1
        if FRAME_PARAMS & set(changes):
            self.publish_frame(sim.params)

    def mirror(self, values) -> None:
        self.node.mirror_parameters(values)

    def failed(self, message: str) -> None:
        self.node.simulation_failed(message)

    # -- publishing -------------------------------------------------------------------------------
    def publish_frame(self, p) -> None:
        """The static transforms on /tf_static (latched), where tf2_ros is importable:
        output.parent_frame_id -> output.frame_id where a parent is set, and output.frame_id ->
        camera.frame_id (the camera's pose) while the camera is on; sent together, so neither
        replaces the other."""
        parent, child = str(p.output_parent_frame_id).lstrip("/"), str(p.output_frame_id).lstrip("/")
        log = self.node.get_logger()
        out = []
        if parent and self._tf is None:
            log.warning(f"output.parent_frame_id '{parent}': no static transform without tf2_ros")
        elif parent == child and parent:
            log.warning(f"output.parent_frame_id equals output.frame_id ('{child}'): no transform")
        elif parent:
            out.append(frames.static_transform(parent, child, p.output_frame_translation, p.output_frame_rotation))
        if p.camera_enabled and self._tf is not None and str(p.camera_frame_id).lstrip("/") != child:
            out.append(camera_transform(p))
        if out:
            self._tf.broadcaster.sendTransform(out)

    def _clock_publisher(self, enabled: bool):
        """The /clock publisher while `output.publish_clock` is on (made on demand, destroyed when
        it is switched off, so no /clock publisher exists otherwise); None when off."""
        if enabled and self._clock_pub is None:
            self._clock_pub = self.node.create_publisher(ClockMsg, "/clock", DEFAULT_QOS)
        elif not enabled and self._clock_pub is not None:
            self.node.destroy_publisher(self._clock_pub)
            self._clock_pub = None
        return self._clock_pub

    def header(self, sim) -> Header:
        return Header(stamp=stamp(sim.time), frame_id=str(sim.params.output_frame_id))

    def _publish_clock(self, sim, t: float) -> None:
        clock = self._clock_publisher(bool(sim.params.output_publish_clock))
        if clock is not None and not self.node.runner_stopping():
            clock.publish(ClockMsg(clock=stamp(t)))

    def _publish_state(self, sim, report=None, first: bool = False, again: bool = False) -> None:
        """Per-step output: points (when subscribed), fracture events and markers; `first` (the
        initial state) also /clock, which a step publishes before it runs (`before_step`);
        `again`: the current state's cloud once more (while paused), whatever the step."""
        p = sim.params
        if self.node.runner_stopping():
            return
        header = self.header(sim)
        want_points = self._points_pub.get_subscription_count() > 0 and (first or again or self._points_due(sim))
        t0 = time.perf_counter()
        surface_only = bool(p.output_points_surface_only)
        if report is not None:
            self._arriving.add(report)
        # the steps whose results have reached the host (on a GPU up to `mirror.MAX_LEAD` steps
        # late: reading one earlier would wait for its step; while paused nothing comes later,
        # so they are taken whole)
        arrived = self._arriving.take(wait=again)
        if any(r.fractures for r in arrived):
            self._surface.invalidate()  # (surface-only clouds follow a topology change as soon as it is known)
        if want_points:  # asynchronous on CUDA: overlaps with the publishes below
            self._staging.begin(sim, self._surface.flags(sim) if surface_only else None)
        self.camera.begin(sim, force=first or again)  # (likewise)
        if first:
            self._publish_clock(sim, sim.time)
        for r in arrived:  # each step's events stamped with its own end time
            if r.fractures:
                step_header = Header(stamp=stamp(r.time), frame_id=header.frame_id)
                if self._events_pub.get_subscription_count() > 0:
                    self._events_pub.publish(fracture_events_to_cloud(step_header, r.fractures))
                self._publish_fracture_markers(sim, step_header, r.fractures)
        self._publish_scene_markers(sim, header)
        if want_points:
            data = self._staging.finish()
            # (on a GPU the host learns of a non-finite step late: the copy that just finished
            # came after the step's row, so a failed step is known here and its cloud withheld)
            if not sim.failed_unrecovered():
                fields = str(p.output_points_fields)
                data = narrow_points(data, fields)
                self._cloud_msg = packed_points_to_cloud(header, data, len(data) // POINT_LAYOUTS[fields].itemsize,
                                                         fields, out=self._cloud_msg)  # (one message, filled again)
                self._points_pub.publish(self._cloud_msg)
                self.clouds_published += 1
                self.node.runner.meter.add_publish(1e3 * (time.perf_counter() - t0))
        if not sim.failed_unrecovered():
            self.camera.finish(Header(stamp=header.stamp, frame_id=str(p.camera_frame_id)))
        else:
            self.camera.discard()

    def _points_due(self, sim) -> bool:
        """A cloud after this step: every output.publish_every steps, or at output.points_rate
        (simulated time) when that is above 0."""
        p = sim.params
        if float(p.output_points_rate) > 0.0:
            return self._points_gate.due(sim.time, float(p.output_points_rate))
        return sim.step_count % int(p.output_publish_every) == 0

    def _marker_sizes(self, sim) -> tuple[float, float]:
        """Plane square and fracture disc sizes [m] from the scene's initial extent."""
        sim_id, extent = self._extent
        if sim_id != id(sim):
            q = np.concatenate([np.asarray(b.positions, np.float64).reshape(-1, 3) for b in sim.scene.bodies]
                               or [np.zeros((1, 3))])
            extent = float(np.linalg.norm(q.max(axis=0) - q.min(axis=0))) or 1.0
            self._extent = (id(sim), extent)
        return 2.0 * extent, 0.05 * extent

    def _publish_fracture_markers(self, sim, header: Header, events) -> None:
        if self.markers_pub.get_subscription_count() == 0:
            return
        _, disc = self._marker_sizes(sim)
        markers = mk.fracture_markers(header, events, first_id=self._fracture_marker_id, size=disc)
        self._fracture_marker_id = (self._fracture_marker_id + len(markers)) % 100_000
        self.markers_pub.publish(mk.marker_array(markers))

    def _publish_scene_markers(self, sim, header: Header) -> None:
        """Barrier planes and projectiles, when they changed or move (throttled)."""
        subscribers = self.markers_pub.get_subscription_count()
        if subscribers == 0:
            self._marker_subscribers = 0
            return
        interactions, version = sim.control.snapshot()
        now = time.monotonic()
        t = sim.time
        planes, projectiles, cylinders = [], [], []
        for name, item in interactions.items():
            if isinstance(item, BarrierPlane):
                planes.append((name, item.point + (t - item.birth) * item.velocity, item.normal))
            elif isinstance(item, Grip):
                shift = item.speed * max(0.0, min(t, item.birth + item.lifetime) - item.birth) \
                    if item.kind == "moving_plane" else 0.0
                planes.append((name, (item.offset + shift) * item.normal, item.normal))
            elif isinstance(item, Projectile):
                projectiles.append(item)
            elif isinstance(item, Cylinder):
                cylinders.append(item)
        moving = bool(projectiles) or any(isinstance(i, (BarrierPlane, Grip)) and (
            np.any(getattr(i, "velocity", 0.0)) or getattr(i, "speed", 0.0)) for i in interactions.values())
        age = now - self._last_marker_wall
        if (version == self._last_control_version and subscribers == self._marker_subscribers
                and not (moving and age > MARKER_PERIOD) and age < MARKER_REFRESH):
            return
        self._last_control_version, self._last_marker_wall = version, now
        self._marker_subscribers = subscribers
        size, _ = self._marker_sizes(sim)
        out = [mk.plane_marker(header, j, point, normal, size=size, name=name)
               for j, (name, point, normal) in enumerate(planes)]
        out += [mk.projectile_marker(header, k, pr.center_at(t), pr.radius) for k, pr in enumerate(projectiles)]
        out += [mk.cylinder_marker(header, k, cy.support, cy.axis, cy.radius, length=size)
                for k, cy in enumerate(cylinders)]
        counts = {mk.NS_PLANES: len(planes), mk.NS_PROJECTILES: len(projectiles), mk.NS_CYLINDERS: len(cylinders)}
        for ns, count in counts.items():
            for stale in range(count, self._marker_ids[ns]):
                out.append(Marker(header=header, ns=ns, id=stale, action=Marker.DELETE))
        self._marker_ids = counts
        if out:
            self.markers_pub.publish(mk.marker_array(out))
