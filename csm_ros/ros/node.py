"""`csm_node`: streams a clustered-shape-matching simulation over ROS 2.

Interface (docs/NODE.md): publishes ``points``, ``fracture_events``, ``fracture_markers``,
``/clock`` and ``/diagnostics``; subscribes ``impulse``, ``projectile``, ``plane`` and
``interaction``; serves ``~/reset``, ``~/pause`` and ``~/step``. All names are relative, so
``--ros-args -r __ns:=/lab`` and remapping work.

Threads: the executor (main thread) runs subscriptions, services, parameter callbacks and the
1 Hz diagnostics timer; the ROS-free `csm_ros.runner.Runner` steps the solver on its own thread,
paces it and hands each step to `csm_ros.ros.stream.StreamPublishers` (the per-step topics, on
that thread). They meet only at step boundaries, through the runner's lock-protected inbox
(parameter changes, commands, reset/pause/step requests), so a running step is never disturbed;
a service answers once the simulation thread has acted on it. The executor side reads the
runner's frozen `Snapshot`, never the simulation (the command inbox `Control` is thread-safe).

Warp's own output (init banner, module loads, warnings) goes through the node's logger,
prefixed "Warp": info at DEBUG, warnings at WARN.
"""

from __future__ import annotations

import sys
import threading
import time
import warnings
from typing import Any

import rclpy
import warp as wp
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Odometry
from rcl_interfaces.msg import SetParametersResult
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from std_msgs.msg import String
from std_srvs.srv import SetBool, Trigger

from csm_ros.ros import commands as cmd
from csm_ros.ros.colliders import ColliderBridge
from csm_ros.ros.diagnostics import diagnostics_message, status_line
from csm_ros.ros.parameters import (descriptor_for, double_from_text, to_parameter, to_ros_value,
                                    validate_parameter)
from csm_ros.ros.stream import DEFAULT_QOS, StreamPublishers, qos_profile
from csm_ros.runner.runner import Runner, build_simulation, check_device
from csm_ros.solver import scene_params
from csm_ros.solver.commands.control import CommandError
from csm_ros.spec.params import PARAM_SPECS, SPEC_BY_NAME, ParamError, apply_overrides, check_consistent

NODE_NAME = "csm_node"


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


def load_scene_spec(name: str):
    """The SceneSpec of a bundled scene name or scene file (raises SceneError)."""
    from csm_ros.scenes import load_scene
    return load_scene(name)


def scene_error_types() -> tuple[type, ...]:
    from csm_ros.spec.errors import SceneError
    return (SceneError, OSError, ValueError)


class CsmNode(Node):
    """The simulation node (see the module docstring)."""

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        route_library_output(self.get_logger())
        self._lock = threading.Lock()
        self._echo: dict[str, Any] = {}
        self._internal_set = False
        self._last_status_log = -float("inf")  # monotonic time of the last status line [s]
        self._pending_scene_check = None
        self.failed = False

        sim, scene_name, explicit = self._build_initial_simulation()
        p = sim.params
        self.stream = StreamPublishers(self, p)
        self.runner = Runner(sim, scene_name, outputs=self.stream, logger=self.get_logger(),
                             load_scene=load_scene_spec, explicit=explicit)
        commands_qos = qos_profile("reliable", p.commands_queue_depth)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", DEFAULT_QOS)
        self.create_subscription(Odometry, "impulse", self._on_impulse, commands_qos)
        self.create_subscription(Odometry, "projectile", self._on_projectile, commands_qos)
        self.create_subscription(Odometry, "plane", self._on_plane, commands_qos)
        self.create_subscription(String, "interaction", self._on_interaction, commands_qos)
        self.colliders = ColliderBridge(self)  # <collider>/pose, /grasp, /wrench (ros/colliders.py)
        self.create_service(Trigger, "~/reset", self._on_reset)
        self.create_service(SetBool, "~/pause", self._on_pause)
        self.create_service(Trigger, "~/step", self._on_step)
        self.add_pre_set_parameters_callback(lambda params: [double_from_text(q) for q in params])
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._accept_parameters)
        self._echo_guard = self.create_guard_condition(self._echo_parameters)
        self.create_timer(1.0, self._publish_diagnostics, clock=Clock(clock_type=ClockType.STEADY_TIME))

        self.runner.start()
        self.get_logger().info(
            f"scene '{sim.scene.name}': {sim.particle_count} particles, {sim.cluster_count} "
            f"clusters on {sim.device}; real-time factor {p.solver_realtime_factor}")

    @property
    def sim(self):
        """The running `Simulation` (the simulation thread's; executor-side code reads
        `runner.snapshot` instead, apart from the thread-safe `sim.control`)."""
        return self.runner.sim

    def runner_stopping(self) -> bool:
        return self.runner.stopping

    # -- start-up ---------------------------------------------------------------------------------
    def _build_initial_simulation(self):
        """Declare every parameter (defaults < the scene's values < command line / params file);
        returns (simulation, scene name, names the user set)."""
        scene_spec = SPEC_BY_NAME["scene"]
        scene_name = self.declare_parameter("scene", scene_spec.default, descriptor_for(scene_spec)).value
        scene = load_scene_spec(scene_name)
        base = scene_params(scene)
        values, explicit = {"scene": scene_name}, set()
        for spec in PARAM_SPECS:
            if spec.name == "scene":
                continue
            p = self.declare_parameter(spec.name, to_ros_value(spec.name, base.get(spec.name)),
                                       descriptor_for(spec))
            values[spec.name] = validate_parameter(p)
            if values[spec.name] != base.get(spec.name):
                explicit.add(spec.name)
        check_device(values["solver.device"])
        params = apply_overrides(base, {k: v for k, v in values.items() if k != "scene"})
        check_consistent(params)
        return build_simulation(scene, params), scene_name, explicit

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
                    check_device(value)
                elif p.name == "scene":
                    self._pending_scene_check = (value, load_scene_spec(value))
            except ParamError as e:
                return SetParametersResult(successful=False, reason=str(e))
            except scene_error_types() as e:
                return SetParametersResult(successful=False, reason=f"scene: {e}")
        try:  # values that fit one by one must also fit together (camera.near < camera.far)
            check_consistent(self.runner.snapshot.params.replace(**{
                p.name: validate_parameter(p) for p in params if p.name in SPEC_BY_NAME and p.name != "scene"}))
        except ParamError as e:
            return SetParametersResult(successful=False, reason=str(e))
        return SetParametersResult(successful=True)

    def _accept_parameters(self, params) -> None:
        """Post-set callback: hand accepted values to the runner (next step boundary)."""
        if self._internal_set:
            return
        changes = {}
        for p in params:
            if p.name not in SPEC_BY_NAME:
                continue
            value = validate_parameter(p)
            if p.name == "scene":
                checked, self._pending_scene_check = self._pending_scene_check, None
                self.runner.change_scene(value, checked[1] if checked and checked[0] == value else None)
            else:
                changes[p.name] = value
        if changes:
            self.runner.change(changes)

    def mirror_parameters(self, values: dict) -> None:
        """(Any thread.) Mirror values the simulation changed into the ROS parameters, on the
        executor thread."""
        with self._lock:
            self._echo.update(values)
        self._echo_guard.trigger()

    def _echo_parameters(self) -> None:
        """Guard-condition callback (executor thread): set the mirrored values."""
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

    # -- commands ---------------------------------------------------------------------------------
    def _param(self, name: str):
        return self.get_parameter(name).value

    def _lookup(self):
        tf = self.stream.tf
        return tf.lookup if tf is not None else None

    def _take(self, topic: str, parse) -> None:
        """Admit one message of `topic` (rate limit), parse it into a command and queue it;
        a refusal is counted with its reason."""
        if not self.runner.intake.admit(topic):
            return
        try:
            self.runner.queue(parse())
        except CommandError as e:
            self.runner.intake.reject(topic, str(e))

    def _on_impulse(self, msg: Odometry) -> None:
        self._take("impulse", lambda: cmd.impulse_from_odometry(
            msg, frame_id=self._param("output.frame_id"), radius=self._param("impulse.radius"),
            lookup=self._lookup()))

    def _on_projectile(self, msg: Odometry) -> None:
        self._take("projectile", lambda: cmd.projectile_from_odometry(
            msg, frame_id=self._param("output.frame_id"), radius=self._param("projectile.radius"),
            momentum_scale=self._param("projectile.momentum_scale"), lookup=self._lookup()))

    def _on_plane(self, msg: Odometry) -> None:
        self._take("plane", lambda: cmd.plane_from_odometry(
            msg, frame_id=self._param("output.frame_id"), lookup=self._lookup()))

    def _on_interaction(self, msg: String) -> None:
        self._take("interaction", lambda: cmd.interaction_from_string(msg.data))

    # -- services ---------------------------------------------------------------------------------
    def _on_reset(self, request, response):
        req = self.runner.submit("reset")
        response.success, response.message = req.success, req.message
        return response

    def _on_pause(self, request, response):
        """Answers once the simulation thread has finished the step in flight (if any)."""
        req = self.runner.submit("pause" if request.data else "resume")
        response.success, response.message = req.success, req.message
        return response

    def _on_step(self, request, response):
        if not self.runner.paused:
            response.success, response.message = False, "not paused: call ~/pause with data=true first"
            return response
        req = self.runner.submit("step")
        response.success, response.message = req.success, req.message
        return response

    def simulation_failed(self, message: str) -> None:
        """(Simulation thread.) The runner stopped on an error: log it and shut the node down."""
        if rclpy.ok(context=self.context):
            self.get_logger().fatal(message)
            self.failed = True
            self.context.try_shutdown()

    # -- diagnostics ------------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        snap = self.runner.snapshot
        stats = self.runner.meter.take()
        outputs = {"points_subscribers": self.stream.points_subscribers(),
                   "clouds_published": self.stream.clouds_published,
                   "camera_images_published": self.stream.camera.images_published, **self.colliders.diagnostics()}
        self._diag_pub.publish(diagnostics_message(f"{self.get_fully_qualified_name()}: simulation", snap, stats,
                                                   self.runner.intake.counts(), outputs))
        # the one-line status of the main job, every output.status_interval seconds (0: never)
        interval = float(snap.params.output_status_interval)
        now = time.monotonic()
        if interval <= 0.0 or now - self._last_status_log < interval - 0.5:
            return
        self._last_status_log = now
        self.get_logger().info(status_line(snap, stats))

    # -- shutdown ---------------------------------------------------------------------------------
    def stop(self, timeout: float = 10.0) -> None:
        """Stop the simulation thread (waits for the running step) and answer pending requests."""
        self.runner.stop(timeout)

    def destroy_node(self):
        self.stop()
        return super().destroy_node()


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
    from csm_ros.ros.entry import ros_only_arguments
    args = ros_only_arguments("csm_node", "Stream a clustered-shape-matching simulation over ROS 2.", args)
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
