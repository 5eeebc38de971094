"""`csm_node`: streams a clustered-shape-matching simulation over ROS 2.

Interface (DESIGN.md, "ROS interface"): publishes ``points``, ``fracture_events``,
``fracture_markers``, ``/clock`` and ``/diagnostics``; subscribes ``impulse``, ``projectile``
and ``plane``; serves ``~/reset``, ``~/pause`` and ``~/step``. All names are relative, so
``--ros-args -r __ns:=/lab`` and remapping work.

Threads: the executor (main thread) runs subscriptions, services, parameter callbacks and the
1 Hz diagnostics timer; one simulation thread steps the solver, paces it and publishes the
per-step topics. They meet only at step boundaries, through a lock-protected inbox
(parameter changes, commands, reset/pause/step requests), so a running step is never disturbed;
a service answers once the simulation thread has acted on it.

Warp's own output (init banner, module loads, warnings) goes through the node's logger,
prefixed "Warp": info at DEBUG, warnings at WARN.
"""

from __future__ import annotations

import sys
import threading
import time
import warnings
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import rclpy
import warp as wp
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rosgraph_msgs.msg import Clock as ClockMsg
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header, String
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import Marker, MarkerArray

from csm_ros.ros import commands as cmd
from csm_ros.ros import frames
from csm_ros.ros import markers as mk
from csm_ros.ros.colliders import ColliderBridge
from csm_ros.ros.intake import CommandIntake
from csm_ros.ros.parameters import (descriptor_for, double_from_text, to_parameter, to_ros_value,
                                    validate_parameter)
from csm_ros.ros.pacing import Pacer, RateMeter
from csm_ros.ros.pointcloud import (FRAGMENT_PALETTE, POINT_DTYPE, fracture_events_to_cloud,
                                    packed_points_to_cloud)
from csm_ros.ros.staging import CloudStaging
from csm_ros.solver.commands.control import CommandError
from csm_ros.solver.commands.interactions import BarrierPlane, Cylinder, Grip, Projectile
from csm_ros.spec.params import PARAM_SPECS, SPEC_BY_NAME, ParamError, apply_overrides

NODE_NAME = "csm_node"

#: QoS of /clock and /diagnostics. The streamed topics take theirs from the parameters
#: (`output.points_*`: reliable, keep-last 2; `output.events_*`: reliable, keep-last 100, so a
#: burst of fractures is kept), the command subscriptions reliable, keep-last `commands.queue_depth`.
DEFAULT_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
#: Topics of the commands, counted apart in /diagnostics.
COMMAND_TOPICS = ("impulse", "projectile", "plane", "interaction")
#: Parameters of the static transform of the simulation frame.
FRAME_PARAMS = {"output.frame_id", "output.parent_frame_id", "output.frame_translation", "output.frame_rotation"}

#: How long a service waits for the simulation thread to act [s] (a scene reload may be slow).
SERVICE_TIMEOUT = 120.0
#: Achieved real-time factor below this fraction of the target raises a WARN.
KEEP_UP_FRACTION = 0.9
#: Moving projectile and plane markers are refreshed at most this often [s, wall] ...
MARKER_PERIOD = 0.1
#: ... and all scene markers at least this often (late RViz subscribers see them too) [s, wall].
MARKER_REFRESH = 1.0


#: Seconds /diagnostics stays at ERROR after a recovery from a non-finite state.
RECOVERY_ERROR_S = 5.0


def qos_profile(reliability: str, depth: int, latched: bool = False) -> QoSProfile:
    """A keep-last QoS; `reliability` is ``"reliable"`` or ``"best_effort"``; `latched`:
    transient-local (late subscribers get the last `depth` messages), else volatile."""
    policy = ReliabilityPolicy.RELIABLE if reliability == "reliable" else ReliabilityPolicy.BEST_EFFORT
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=int(depth), reliability=policy,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


#: While paused, the last cloud is published again this often [s] (a subscriber that joins then
#: sees the state; a paused simulation publishes nothing else).
PAUSED_REPUBLISH_S = 1.0


class WarpToRos:
    """A Warp logger (`wp.set_logger`) writing through a ROS logger: Warp's info and debug
    (banner, "Module ... load" lines) at DEBUG, its warnings at WARN, its errors at ERROR.
    Each level has its own call site (rclpy refuses a severity change at one call site)."""

    def __init__(self, logger):
        self.logger = logger

    def debug(self, message: str) -> None:
        self.logger.debug(f"Warp: {message}")

    def info(self, message: str) -> None:
        self.logger.debug(f"Warp: {message.rstrip()}")

    def warning(self, message: str, category=None, stacklevel: int = 1) -> None:
        self.logger.warning(f"Warp {getattr(category, '__name__', 'Warning')}: {message}")

    def error(self, message: str) -> None:
        self.logger.error(f"Warp: {message}")


def route_library_output(logger) -> None:
    """Warp's output and Python warnings go through `logger` (a ROS logger), not raw stdout."""
    wp.set_logger(WarpToRos(logger))

    def show(message, category, filename, lineno, file=None, line=None):
        logger.warning(f"{category.__name__}: {message} ({filename}:{lineno})")
    warnings.showwarning = show


def stamp(t: float) -> Time:
    """builtin_interfaces/Time of a simulated time `t` [s] (t >= 0)."""
    ns = int(round(max(t, 0.0) * 1e9))
    return Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def load_scene_spec(name: str):
    """The SceneSpec of a bundled scene name or scene file (raises SceneError)."""
    from csm_ros.scenes import load_scene
    return load_scene(name)


def scene_error_types() -> tuple[type, ...]:
    from csm_ros.spec.errors import SceneError
    return (SceneError, OSError, ValueError)


@dataclass
class _Request:
    """A service request handed to the simulation thread; `done` is set with the outcome."""

    kind: str
    done: threading.Event = field(default_factory=threading.Event)
    success: bool = False
    message: str = ""


class CsmNode(Node):
    """The simulation node (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        route_library_output(self.get_logger())
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._inbox_params: dict[str, Any] = {}
        self._inbox_scene = None
        self._commands: deque = deque()
        self._requests: deque = deque()
        self._echo: dict[str, Any] = {}
        self._internal_set = False
        self._paused = False
        self._captures = 0
        self._fractures_total = 0
        self._last_status_log = -float("inf")  # monotonic time of the last status line [s]
        self._last_paused_publish = -float("inf")  # monotonic time the paused state was last published [s]
        self._recoveries = 0  # non-finite states recovered from (`Simulation` docstring)
        self._last_recovery: tuple[float, str] | None = None  # (wall time, what was done)
        self._status = "starting"
        self._meter = RateMeter()
        self._pacer = Pacer()
        self._due = 0.0  # monotonic time [s] at which the next step is due
        self._staging = CloudStaging(FRAGMENT_PALETTE)  # the cloud packed on the device, one copy
        self._marker_ids = {mk.NS_PLANES: 0, mk.NS_PROJECTILES: 0, mk.NS_CYLINDERS: 0}
        self._fracture_marker_id = 0
        self._last_marker_wall = 0.0
        self._last_control_version = -1
        self._marker_subscribers = 0
        self._report = None
        self._clouds_published = 0
        self.failed = False
        self._pending_scene_check = None
        self._extent = (None, 1.0)
        #: parameters the user set (command line, params file, at runtime): a scene change keeps them
        self._explicit: set[str] = set()

        self.sim = self._build_initial_simulation()
        self._status = "running"

        p = self.sim.params
        self._intake = CommandIntake(COMMAND_TOPICS, p.commands_max_rate, p.commands_queue_depth,
                                     self.get_logger().warning)
        points_qos = qos_profile(p.output_points_reliability, p.output_points_depth, bool(p.output_points_latched))
        events_qos = qos_profile(p.output_events_reliability, p.output_events_depth)
        markers_qos = qos_profile(p.output_events_reliability, p.output_events_depth, bool(p.output_markers_latched))
        commands_qos = qos_profile("reliable", p.commands_queue_depth)
        self._points_pub = self.create_publisher(PointCloud2, "points", points_qos)
        self._events_pub = self.create_publisher(PointCloud2, "fracture_events", events_qos)
        self._markers_pub = self.create_publisher(MarkerArray, "fracture_markers", markers_qos)
        self._clock_pub = None  # created while output.publish_clock is on (`_clock_publisher`)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
        self.create_subscription(Odometry, "impulse", self._on_impulse, commands_qos)
        self.create_subscription(Odometry, "projectile", self._on_projectile, commands_qos)
        self.create_subscription(Odometry, "plane", self._on_plane, commands_qos)
        self.create_subscription(String, "interaction", self._on_interaction, commands_qos)
        self._colliders = ColliderBridge(self)  # <collider>/pose, /grasp, /wrench (ros/colliders.py)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_service(SetBool, "~/pause", self._on_pause)
        self.create_service(Trigger, "~/step", self._on_step)
        self._tf = frames.tf_support(self)
        if self._tf is None:
            self.get_logger().info(
                "tf2_ros is not importable (no tf2 wheels on the pip path): commands are taken only in "
                f"'{p.output_frame_id}' or with an empty frame_id (no tf lookup), and no static transform "
                "is published")
        self._publish_frame()
        self.add_pre_set_parameters_callback(lambda params: [double_from_text(q) for q in params])
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._accept_parameters)
        self._echo_guard = self.create_guard_condition(self._echo_parameters)
        self.create_timer(1.0, self._publish_diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME))

        self._thread = threading.Thread(target=self._run, name="csm_sim", daemon=True)
        self._thread.start()
        self.get_logger().info(
            f"scene '{self.sim.scene.name}': {self.sim.particle_count} particles, {self.sim.cluster_count} "
            f"clusters on {self.sim.device}; real-time factor {self.sim.params.solver_realtime_factor}")

    # -- start-up ---------------------------------------------------------------------------------
    def _build_initial_simulation(self):
        """Declare every parameter (defaults < the scene's values < command line / params file)."""
        from csm_ros.solver import Simulation, scene_params
        scene_spec = SPEC_BY_NAME["scene"]
        scene_name = self.declare_parameter("scene", scene_spec.default, descriptor_for(scene_spec)).value
        scene = load_scene_spec(scene_name)
        self._scene_name = scene_name
        # the scene the simulation runs once the queued reload (if any) is done, and whether the
        # simulation thread is loading one now (`_accept_parameters` compares with these)
        self._scene_wanted, self._scene_loading = scene_name, False
        base = scene_params(scene)
        values = {"scene": scene_name}
        for spec in PARAM_SPECS:
            if spec.name == "scene":
                continue
            p = self.declare_parameter(spec.name, to_ros_value(spec.name, base.get(spec.name)),
                                       descriptor_for(spec))
            values[spec.name] = validate_parameter(p)
            if values[spec.name] != base.get(spec.name):
                self._explicit.add(spec.name)
        self._check_device(values["solver.device"])
        params = apply_overrides(base, {k: v for k, v in values.items() if k != "scene"})
        return add_parameter_colliders(Simulation(scene, params))

    @staticmethod
    def _check_device(name: str) -> str:
        from csm_ros.solver.data.model import resolve_device
        try:
            return resolve_device(name)
        except (ValueError, RuntimeError) as e:
            raise ParamError(f"solver.device: {e}") from None

    # -- parameters -------------------------------------------------------------------------------
    def _validate_parameters(self, params) -> SetParametersResult:
        """On-set callback: refuse bad values with a reason; nothing is applied here."""
        if self._internal_set:
            return SetParametersResult(successful=True)
        for p in params:
            if p.name not in SPEC_BY_NAME:
                continue
            try:
                value = validate_parameter(p)
                if p.name == "solver.device":
                    self._check_device(value)
                elif p.name == "scene":
                    self._pending_scene_check = (value, load_scene_spec(value))
            except ParamError as e:
                return SetParametersResult(successful=False, reason=str(e))
            except scene_error_types() as e:
                return SetParametersResult(successful=False, reason=f"scene: {e}")
        return SetParametersResult(successful=True)

    def _accept_parameters(self, params) -> None:
        """Post-set callback: hand accepted values to the simulation thread (next step boundary)."""
        if self._internal_set:
            return
        with self._lock:
            for p in params:
                if p.name not in SPEC_BY_NAME:
                    continue
                value = validate_parameter(p)
                if p.name == "scene":
                    checked, self._pending_scene_check = self._pending_scene_check, None
                    if value == self._scene_wanted:
                        continue  # the scene it runs, or is about to run, already: nothing to reload
                    self._scene_wanted = value
                    if value == self._scene_name and not self._scene_loading:
                        self._inbox_scene = None  # set back before the boundary: no change
                        continue
                    # (while a reload runs, setting the old scene back queues it again)
                    spec = checked[1] if checked and checked[0] == value else load_scene_spec(value)
                    self._inbox_scene = (value, spec)
                elif not self._same_value(p.name, value, self._inbox_params.get(p.name, self.sim.params.get(p.name))):
                    self._inbox_params[p.name] = value
                    self._explicit.add(p.name)
        self._wake.set()

    def _same_value(self, name: str, value, current) -> bool:
        """Whether setting `name` to `value` changes nothing (a device name resolving to the
        device it runs on counts as the same)."""
        if name == "solver.device":
            return self._check_device(value) == self._check_device(current)
        return value == current

    def _echo_parameters(self) -> None:
        """Guard-condition callback (executor thread): mirror values the simulation changed
        (a new scene's own settings) into the ROS parameters."""
        with self._lock:
            echo, self._echo = self._echo, {}
        params = [to_parameter(name, value) for name, value in echo.items()
                  if not SPEC_BY_NAME[name].read_only and self.has_parameter(name)]
        if not params:
            return
        self._internal_set = True
        try:
            for result, p in zip(self.set_parameters(params), params):
                if not result.successful:
                    self.get_logger().warning(f"could not mirror {p.name}: {result.reason}")
        finally:
            self._internal_set = False

    def _apply_inbox(self) -> None:
        """At a step boundary: adopt parameter changes and scene reloads."""
        with self._lock:
            changes, self._inbox_params = self._inbox_params, {}
            scene, self._inbox_scene = self._inbox_scene, None
            self._scene_loading = scene is not None
        sim = self.sim
        if scene is not None:
            try:
                self._reload_scene(scene, changes)
            finally:
                with self._lock:
                    self._scene_loading = False
            return
        # a value set and set back before this boundary is no change (no migration, no recapture)
        changes = {k: v for k, v in changes.items() if not self._same_value(k, v, sim.params.get(k))}
        if not changes:
            return
        new = apply_overrides(sim.params, changes)
        if "solver.device" in changes:
            old_device = sim.device
            sim.to_device(self._check_device(new.solver_device))
            self.get_logger().info(f"migrated the simulation from {old_device} to {sim.device}")
        sim.set_params(new)
        if "commands.max_rate" in changes:
            self._intake.configure(new.commands_max_rate, new.commands_queue_depth)
        if "solver.realtime_factor" in changes:
            self._restart_pacing()
        if self._needs_marker_refresh(changes):
            self._last_control_version = -1
        if FRAME_PARAMS & set(changes):
            self._publish_frame()

    @staticmethod
    def _needs_marker_refresh(changes) -> bool:
        return "output.frame_id" in changes

    def _publish_frame(self) -> None:
        """The static transform output.parent_frame_id -> output.frame_id on /tf_static (latched),
        where tf2_ros is importable and a parent is set."""
        p = self.sim.params
        parent, child = str(p.output_parent_frame_id).lstrip("/"), str(p.output_frame_id).lstrip("/")
        if self._tf is None or not parent:
            if parent:
                self.get_logger().warning(f"output.parent_frame_id '{parent}': no static transform without tf2_ros")
            return
        if parent == child:
            self.get_logger().warning(f"output.parent_frame_id equals output.frame_id ('{child}'): no transform")
            return
        self._tf.broadcaster.sendTransform(
            frames.static_transform(parent, child, p.output_frame_translation, p.output_frame_rotation))

    def _reload_scene(self, scene, changes: dict) -> None:
        """Replace the simulation: defaults < the new scene's values < what the user set."""
        from csm_ros.solver import Simulation, scene_params
        name, spec = scene
        old = self.sim
        self._status = f"loading scene '{name}'"
        try:
            with self._lock:
                kept = {k: old.params.get(k) for k in self._explicit}
            params = scene_params(spec, overrides={**kept, **changes})
            sim = add_parameter_colliders(Simulation(spec, params))
        except Exception as e:  # noqa: BLE001 - keep running the old scene
            self.get_logger().error(f"could not load scene '{name}': {e}; keeping '{self._scene_name}'")
            with self._lock:
                self._echo["scene"] = self._scene_name
                self._inbox_params = {**changes, **self._inbox_params}
                if self._inbox_scene is None:  # (nothing newer queued meanwhile)
                    self._scene_wanted = self._scene_name
            self._echo_guard.trigger()
            self._status = "running"
            return
        self.sim = sim
        self._scene_name = name
        with self._lock:
            self._echo.update({s.name: params.get(s.name) for s in PARAM_SPECS if s.name != "scene"
                               and s.name not in changes and params.get(s.name) != old.params.get(s.name)})
        self._echo_guard.trigger()
        self._after_restart()
        self._publish_frame()
        self._status = "running"
        self.get_logger().info(f"loaded scene '{spec.name}': {sim.particle_count} particles, "
                               f"{sim.cluster_count} clusters on {sim.device}")

    # -- commands ---------------------------------------------------------------------------------
    def _clock_publisher(self, enabled: bool):
        """The /clock publisher while `output.publish_clock` is on (made on demand, destroyed when
        it is switched off, so no /clock publisher exists otherwise); None when off."""
        if enabled and self._clock_pub is None:
            self._clock_pub = self.create_publisher(ClockMsg, "/clock", DEFAULT_QOS)
        elif not enabled and self._clock_pub is not None:
            self.destroy_publisher(self._clock_pub)
            self._clock_pub = None
        return self._clock_pub

    def _reject(self, topic: str, reason: str) -> None:
        self._intake.reject(topic, reason)

    def _queue(self, command) -> None:
        with self._lock:
            self._commands.append(command)
        self._wake.set()

    def _param(self, name: str):
        return self.get_parameter(name).value

    def _lookup(self):
        return self._tf.lookup if self._tf is not None else None

    def _on_impulse(self, msg: Odometry) -> None:
        if not self._intake.admit("impulse"):
            return
        try:
            self._queue(cmd.impulse_from_odometry(msg, frame_id=self._param("output.frame_id"),
                                                  radius=self._param("impulse.radius"), lookup=self._lookup()))
        except CommandError as e:
            self._reject("impulse", str(e))

    def _on_projectile(self, msg: Odometry) -> None:
        if not self._intake.admit("projectile"):
            return
        try:
            self._queue(cmd.projectile_from_odometry(
                msg, frame_id=self._param("output.frame_id"), radius=self._param("projectile.radius"),
                momentum_scale=self._param("projectile.momentum_scale"), lookup=self._lookup()))
        except CommandError as e:
            self._reject("projectile", str(e))

    def _on_plane(self, msg: Odometry) -> None:
        if not self._intake.admit("plane"):
            return
        try:
            self._queue(cmd.plane_from_odometry(msg, frame_id=self._param("output.frame_id"), lookup=self._lookup()))
        except CommandError as e:
            self._reject("plane", str(e))

    def _on_interaction(self, msg: String) -> None:
        if not self._intake.admit("interaction"):
            return
        try:
            self._queue(cmd.interaction_from_string(msg.data))
        except CommandError as e:
            self._reject("interaction", str(e))

    def _apply_commands(self) -> None:
        with self._lock:
            queued = list(self._commands)
            self._commands.clear()
        control = self.sim.control
        for c in queued:
            try:
                if isinstance(c, cmd.ImpulseCommand):
                    control.add_impulse(c.center, c.radius, c.linear, c.angular)
                elif isinstance(c, cmd.ProjectileCommand):
                    control.add_projectile(c.start, c.velocity, c.radius, c.momentum_scale, time=self.sim.time)
                elif isinstance(c, cmd.PlaneRemovalCommand):
                    control.remove_plane(c.name)
                elif isinstance(c, cmd.InteractionCommand):
                    if c.remove is not None:
                        control.remove(c.remove)
                    else:
                        control.add_spec(c.spec, time=self.sim.time)
                else:
                    control.set_plane(c.name, c.point, c.normal, c.velocity, time=self.sim.time)
            except CommandError as e:
                self._reject(c.topic, str(e))
            else:
                self._intake.accept(c.topic)

    # -- services ---------------------------------------------------------------------------------
    def _submit(self, kind: str) -> _Request:
        req = _Request(kind)
        with self._lock:
            self._requests.append(req)
        self._wake.set()
        if not req.done.wait(SERVICE_TIMEOUT):
            req.success, req.message = False, f"{kind}: timed out waiting for the simulation thread"
        return req

    def _on_reset(self, request, response):
        req = self._submit("reset")
        response.success, response.message = req.success, req.message
        return response

    def _on_pause(self, request, response):
        """Answers once the simulation thread has finished the step in flight (if any)."""
        req = self._submit("pause" if request.data else "resume")
        response.success, response.message = req.success, req.message
        return response

    def _on_step(self, request, response):
        with self._lock:
            paused = self._paused
        if not paused:
            response.success, response.message = False, "not paused: call ~/pause with data=true first"
            return response
        req = self._submit("step")
        response.success, response.message = req.success, req.message
        return response

    # -- the simulation thread --------------------------------------------------------------------
    def _run(self) -> None:
        try:
            self._publish_state(first=True)
            was_paused = False
            while not self._stop.is_set():
                self._apply_inbox()
                with self._lock:
                    requests = list(self._requests)
                    self._requests.clear()
                for req in requests:
                    self._serve(req)
                with self._lock:
                    paused = self._paused
                if paused:
                    was_paused = True
                    now = time.monotonic()
                    if now - self._last_paused_publish >= PAUSED_REPUBLISH_S:
                        self._last_paused_publish = now
                        self._publish_state(again=True)  # the paused state for late subscribers
                    self._wake.wait(0.05)
                    self._wake.clear()
                    continue
                if was_paused:
                    self._restart_pacing()
                    was_paused = False
                now = time.monotonic()
                if now < self._due:  # early: the next step's buffer growth or graph capture now, off the step
                    done = self.sim.prepare_step()
                    self._captures += "capture" in done
                    if done:
                        continue
                if now < self._due:  # early: sleep, but wake for commands, parameters, services
                    self._wake.wait(self._due - now)
                    self._wake.clear()
                    continue
                self._step_once()
                wait = self._pacer.delay(self.sim.time, float(self.sim.params.solver_realtime_factor))
                self._due = time.monotonic() + wait
        except Exception as e:  # noqa: BLE001 - report, then stop the node
            if not self._stop.is_set() and rclpy.ok(context=self.context):
                self.get_logger().fatal(f"simulation thread failed: {type(e).__name__}: {e}")
                self._status = f"failed: {e}"
                self.failed = True
                self.context.try_shutdown()

    def _serve(self, req: _Request) -> None:
        try:
            if req.kind == "reset":
                self.sim.reset()
                self._after_restart()
                req.success, req.message = True, f"reset scene '{self.sim.scene.name}' to t=0"
            elif req.kind in ("pause", "resume"):
                with self._lock:
                    self._paused = req.kind == "pause"
                req.success = True
                req.message = ("paused" if self._paused else "running") + f" at t={self.sim.time:.6f} s"
            elif req.kind == "step":
                report = self._step_once()
                req.success, req.message = True, f"step {report.step}, t={report.time:.6f} s"
        except Exception as e:  # noqa: BLE001 - the service reports it
            req.success, req.message = False, f"{req.kind} failed: {type(e).__name__}: {e}"
        finally:
            req.done.set()

    def _restart_pacing(self) -> None:
        self._pacer.restart()
        self._due = 0.0

    def _after_restart(self) -> None:
        """After a reset or a scene reload: the counts of the old run end with it."""
        self._fractures_total, self._report = 0, None
        self._restart_pacing()
        self._last_control_version = -1
        self._fracture_marker_id = 0
        if self._markers_pub.get_subscription_count() > 0:
            self._markers_pub.publish(mk.marker_array([mk.delete_all(self._header())]))
        self._marker_ids = {mk.NS_PLANES: 0, mk.NS_PROJECTILES: 0, mk.NS_CYLINDERS: 0}
        self._publish_state(first=True)

    def _step_once(self):
        self._apply_commands()
        sim = self.sim
        t_before = sim.time
        # /clock for the step's end time goes out before the step runs: the step's cloud follows it
        # by the step's computation, so a subscriber seldom finds both waiting at once (rclpy's
        # executor then takes them in the order the subscriptions were created).
        self._publish_clock(t_before + float(sim.params.solver_dt))
        self._colliders.check()
        report = sim.step()
        self._colliders.publish(sim)
        if report.recovery is not None:
            self._recovered(report.recovery)
        self._report = report
        self._captures += report.launch == "capture"
        self._fractures_total += len(report.fractures)
        self._meter.add_step(sim.time - t_before, report.wall_ms, len(report.fractures))
        self._publish_state(report=report)
        return report

    def _recovered(self, recovery) -> None:
        """A step ended non-finite and the simulation went back to its checkpoint: say so (log
        and /diagnostics ERROR for `RECOVERY_ERROR_S`) and mirror the reverted parameters."""
        text = recovery.describe()
        self._recoveries += 1
        self._last_recovery = (time.monotonic(), text)
        self.get_logger().error(text)
        if recovery.reverted:
            with self._lock:
                self._echo.update({name: old for name, (_, old) in recovery.reverted.items()})
            self._echo_guard.trigger()

    def _header(self) -> Header:
        return Header(stamp=stamp(self.sim.time), frame_id=str(self.sim.params.output_frame_id))

    def _publish_clock(self, t: float) -> None:
        clock = self._clock_publisher(bool(self.sim.params.output_publish_clock))
        if clock is not None and not self._stop.is_set():
            clock.publish(ClockMsg(clock=stamp(t)))

    def _publish_state(self, report=None, first: bool = False, again: bool = False) -> None:
        """Per-step output: points (when subscribed), fracture events and markers; `first` (the
        initial state) also /clock, which a step publishes before it runs (`_step_once`);
        `again`: the current state's cloud once more (while paused), whatever the step."""
        sim, p = self.sim, self.sim.params
        if self._stop.is_set():
            return
        header = self._header()
        want_points = self._points_pub.get_subscription_count() > 0 and (
            first or again or sim.step_count % int(p.output_publish_every) == 0)
        t0 = time.perf_counter()
        if want_points:
            self._staging.begin(sim)  # asynchronous on CUDA: overlaps with the publishes below
        if first:
            self._publish_clock(sim.time)
        if report is not None and report.fractures:
            if self._events_pub.get_subscription_count() > 0:
                self._events_pub.publish(fracture_events_to_cloud(header, report.fractures))
            self._publish_fracture_markers(header, report.fractures)
        self._publish_scene_markers(header)
        if want_points:
            data = self._staging.finish()
            # (on a GPU the host learns of a non-finite step late: the copy that just finished
            # came after the step's row, so a failed step is known here and its cloud withheld)
            if not sim.failed_unrecovered():
                self._points_pub.publish(packed_points_to_cloud(header, data, len(data) // POINT_DTYPE.itemsize))
                self._clouds_published += 1
                self._meter.add_publish(1e3 * (time.perf_counter() - t0))

    def _marker_sizes(self) -> tuple[float, float]:
        """Plane square and fracture disc sizes [m] from the scene's initial extent."""
        sim_id, extent = self._extent
        if sim_id != id(self.sim):
            q = np.concatenate([np.asarray(b.positions, np.float64).reshape(-1, 3) for b in self.sim.scene.bodies]
                               or [np.zeros((1, 3))])
            extent = float(np.linalg.norm(q.max(axis=0) - q.min(axis=0))) or 1.0
            self._extent = (id(self.sim), extent)
        return 2.0 * extent, 0.05 * extent

    def _publish_fracture_markers(self, header: Header, events) -> None:
        if self._markers_pub.get_subscription_count() == 0:
            return
        _, disc = self._marker_sizes()
        markers = mk.fracture_markers(header, events, first_id=self._fracture_marker_id, size=disc)
        self._fracture_marker_id = (self._fracture_marker_id + len(markers)) % 100_000
        self._markers_pub.publish(mk.marker_array(markers))

    def _publish_scene_markers(self, header: Header) -> None:
        """Barrier planes and projectiles, when they changed or move (throttled)."""
        subscribers = self._markers_pub.get_subscription_count()
        if subscribers == 0:
            self._marker_subscribers = 0
            return
        interactions, version = self.sim.control.snapshot()
        now = time.monotonic()
        t = self.sim.time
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
        size, _ = self._marker_sizes()
        out = [mk.plane_marker(header, j, point, normal, size=size, name=name)
               for j, (name, point, normal) in enumerate(planes)]
        out += [mk.projectile_marker(header, k, pr.center_at(t), pr.radius) for k, pr in enumerate(projectiles)]
        out += [mk.cylinder_marker(header, k, cy.support, cy.axis, cy.radius, length=size)
                for k, cy in enumerate(cylinders)]
        counts = {mk.NS_PLANES: len(planes), mk.NS_PROJECTILES: len(projectiles), mk.NS_CYLINDERS: len(cylinders)}
        for ns, count in counts.items():
            for stale in range(count, self._marker_ids[ns]):
                m = Marker(header=header, ns=ns, id=stale, action=Marker.DELETE)
                out.append(m)
        self._marker_ids = counts
        if out:
            self._markers_pub.publish(mk.marker_array(out))

    # -- diagnostics ------------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        stats = self._meter.take()
        sim = self.sim
        p = sim.params
        with self._lock:
            paused = self._paused
        intake = self._intake.counts()
        interactions = self.sim.control.snapshot()[0].values()
        target = float(p.solver_realtime_factor)
        achieved = stats["realtime_factor"]
        status = DiagnosticStatus()
        status.name = f"{self.get_fully_qualified_name()}: simulation"
        status.hardware_id = str(sim.device)
        status.level = DiagnosticStatus.OK
        recent = self._last_recovery
        if self._status.startswith("failed"):
            status.level, status.message = DiagnosticStatus.ERROR, self._status
        elif recent is not None and time.monotonic() - recent[0] < RECOVERY_ERROR_S:
            status.level, status.message = DiagnosticStatus.ERROR, recent[1]
        elif self._status != "running":
            status.message = self._status
        elif paused:
            status.message = "paused"
        elif target > 0.0 and achieved < KEEP_UP_FRACTION * target:
            status.level = DiagnosticStatus.WARN
            status.message = (f"solver cannot keep up: real-time factor {achieved:.3f} of {target:g} "
                              f"(mean step {stats['step_ms_mean']:.1f} ms); running as fast as it can, no backlog")
        else:
            status.message = f"running at real-time factor {achieved:.3f}" + (
                f" (target {target:g})" if target > 0.0 else " (as fast as possible)")
        model = sim.model
        report = self._report
        values = {
            "scene": sim.scene.name,
            "device": sim.device,
            "paused": paused,
            "sim_time_s": f"{sim.time:.6f}",
            "step": sim.step_count,
            "dt_s": p.solver_dt,
            "step_ms_mean": f"{stats['step_ms_mean']:.3f}",
            "step_ms_max": f"{stats['step_ms_max']:.3f}",
            "publish_ms_mean": f"{stats['publish_ms_mean']:.3f}",
            "steps_per_second": f"{stats['steps_per_second']:.2f}",
            "realtime_factor_target": target,
            "realtime_factor_achieved": f"{achieved:.4f}",
            "fell_behind_count": self._pacer.behind_count,
            "particles": sim.particle_count,
            "clusters": sim.cluster_count,
            "fragments": report.fragment_count if report is not None else 1,
            "fractures_last_period": stats["fractures"],
            "fractures_total": self._fractures_total,
            "rejected_commands": intake["rejected"],
            "last_rejection": intake["last_rejection"],
            **{f"commands_{topic}_{what}": c[i] for topic, c in intake["topics"].items()
               for i, what in enumerate(("accepted", "rejected", "rate_limited", "received"))},
            "interactions": len(interactions),
            "projectiles": sum(isinstance(i, Projectile) for i in interactions),
            "projectiles_expired": sim.control.expired_projectiles,
            "graph_captures": self._captures,
            "nonfinite_recoveries": self._recoveries,
            "last_recovery": recent[1] if recent is not None else "",
            "particle_buffer_use": f"{sim.particle_count / max(getattr(model, 'particle_capacity', 1), 1):.3f}",
            "cluster_buffer_use": f"{sim.cluster_count / max(getattr(model, 'cluster_capacity', 1), 1):.3f}",
            "points_subscribers": self._points_pub.get_subscription_count(),
            "clouds_published": self._clouds_published,
            **self._colliders.diagnostics(),
        }
        status.values = [KeyValue(key=k, value=str(v)) for k, v in values.items()]
        msg = DiagnosticArray()
        msg.header.stamp = stamp(sim.time)
        msg.status = [status]
        self._diag_pub.publish(msg)
        # the one-line status of the main job, every output.status_interval seconds (0: never)
        interval = float(p.output_status_interval)
        now = time.monotonic()
        if interval <= 0.0 or now - self._last_status_log < interval - 0.5:
            return
        self._last_status_log = now
        self.get_logger().info(
            f"t={sim.time:.3f} s  steps/s={stats['steps_per_second']:.1f}  rtf={achieved:.3f}  "
            f"particles={sim.particle_count}  clusters={sim.cluster_count}  fragments={values['fragments']}  "
            f"fractures={self._fractures_total}  device={sim.device}" + ("  (paused)" if paused else ""))

    # -- shutdown ---------------------------------------------------------------------------------
    def stop(self, timeout: float = 10.0) -> None:
        """Stop the simulation thread (waits for the running step) and answer pending requests."""
        self._stop.set()
        self._wake.set()
        if self._thread.is_alive() and threading.current_thread() is not self._thread:
            self._thread.join(timeout)
        with self._lock:
            pending = list(self._requests)
            self._requests.clear()
        for req in pending:
            req.success, req.message = False, "node is shutting down"
            req.done.set()

    def destroy_node(self):
        self.stop()
        return super().destroy_node()


def add_parameter_colliders(sim):
    """The colliders of the ``colliders`` parameter, added to `sim`'s interactions."""
    from csm_ros.solver.commands.interactions import interaction_from_spec
    from csm_ros.spec.colliders import colliders_from_text

    for spec in colliders_from_text(str(sim.params.colliders)):
        sim.control.add(spec["name"], interaction_from_spec(spec, birth=sim.time))
    return sim


def exit_code_for(error: Exception, context=None) -> int:
    """Exit status for an exception that ended `spin`: 0 when the context was already shut down.

    A SIGINT/SIGTERM shuts the context down while a timer callback may be running; that callback's
    rcl call then fails ("publisher's context is invalid"), which is the shutdown, not a failure.
    Any other exception (a bad scene or parameter at start-up, a failing callback) is logged as
    fatal and gives 1.
    """
    if not rclpy.ok(context=context):
        return 0
    rclpy.logging.get_logger(NODE_NAME).fatal(f"{type(error).__name__}: {error}")
    return 1


def main(args=None) -> None:
    """Console entry point `csm_node` (clean exit on Ctrl-C and SIGTERM)."""
    rclpy.init(args=args)
    node = None
    code = 0
    try:
        node = CsmNode()
        executor = SingleThreadedExecutor()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as e:  # noqa: BLE001 - a bad scene or parameter at start-up
        code = exit_code_for(e)
    finally:
        if node is not None:
            code = code or (1 if node.failed else 0)
            node.destroy_node()
        rclpy.try_shutdown()
    if code:
        sys.exit(code)


if __name__ == "__main__":
    main()
