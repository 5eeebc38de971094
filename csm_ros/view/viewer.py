"""`csm_view`: the node's stream as a live 3D view in a web browser (viser), without RViz::

    csm_view                      # then open http://127.0.0.1:8080
    csm_view --port 8090 --ros-args -r __ns:=/lab

Subscribes to ``points`` (PointCloud2, coloured by its `fragment` field), ``fracture_events``
(PointCloud2: each location shown `--fracture-lifetime` seconds) and ``fracture_markers``
(MarkerArray: spheres, boxes and cylinders for their lifetime). Names are relative, so
``--ros-args`` namespacing and remapping work. The web server binds to 127.0.0.1 unless
`--host` says otherwise; the browser client ships with viser (nothing is fetched from the
internet). ROS discovery is kept on this machine (`csm_ros.ros.discovery`).

Clouds are drawn at most `--rate` times a second (the newest wins; none queue up). A message
that cannot be shown (a missing field, short data, a non-finite marker) is logged with its
reason and skipped.
"""

from __future__ import annotations

import argparse
import sys
import time

import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import PointCloud2
from visualization_msgs.msg import MarkerArray

from csm_ros.ros.discovery import VARIABLE, keep_discovery_local
from csm_ros.view.decode import fracture_locations, points_for_view
from csm_ros.view.scene import UP_AXES, ViewScene
from csm_ros.view.shapes import marker_actions

NODE_NAME = "csm_view"
#: Same QoS as the node's publishers: reliable; the cloud keeps only the newest.
POINTS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE)
EVENTS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100, reliability=ReliabilityPolicy.RELIABLE)
#: Addresses that keep the web server on this machine.
LOOPBACK = ("127.0.0.1", "localhost", "::1")
#: Seconds between two warnings about the same topic.
WARN_PERIOD = 5.0


class ViewerNode(Node):
    """Feeds a `ViewScene` from the stream (all callbacks on one executor thread). A message
    that cannot be shown is counted in `rejected` and logged (`_reject`); none ends the viewer."""

    def __init__(self, scene: ViewScene, *, rate: float = 30.0, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self.scene = scene
        self.rejected = 0
        self._warned: dict[str, tuple[float, int]] = {}  # topic -> (last warning [s], skipped since)
        self._pending: PointCloud2 | None = None
        self._status = scene.server.gui.add_markdown("waiting for a cloud on "
                                                     f"`{self.resolve_topic_name('points')}`")
        scene.server.gui.add_button("Frame body").on_click(lambda _: self.scene.frame())
        self.create_subscription(PointCloud2, "points", self._on_points, POINTS_QOS)
        self.create_subscription(PointCloud2, "fracture_events", self._on_events, EVENTS_QOS)
        self.create_subscription(MarkerArray, "fracture_markers", self._on_markers, EVENTS_QOS)
        self.create_timer(1.0 / rate, self._update)

    def _reject(self, topic: str, reason: str) -> None:
        """Count a message that cannot be shown; warn at most every `WARN_PERIOD` s per topic."""
        self.rejected += 1
        now = time.monotonic()
        last, skipped = self._warned.get(topic, (float("-inf"), 0))
        if now - last < WARN_PERIOD:
            self._warned[topic] = (last, skipped + 1)
            return
        more = f" ({skipped} more since the last warning)" if skipped else ""
        self.get_logger().warning(f"rejected a message on {self.resolve_topic_name(topic)}: {reason}{more}")
        self._warned[topic] = (now, 0)

    def _on_points(self, msg: PointCloud2) -> None:
        self._pending = msg  # the newest wins; decoded at the next update

    def _on_events(self, msg: PointCloud2) -> None:
        try:
            self.scene.add_fractures(fracture_locations(msg))
        except Exception as e:  # noqa: BLE001 - a malformed message must not end the viewer
            self._reject("fracture_events", _reason(e))

    def _on_markers(self, msg: MarkerArray) -> None:
        try:
            actions, rejected = marker_actions(msg)
            self.scene.apply(actions)
        except Exception as e:  # noqa: BLE001 - a malformed message must not end the viewer
            actions, rejected = [], [_reason(e)]
        for reason in rejected:
            self._reject("fracture_markers", reason)

    def _update(self) -> None:
        msg, self._pending = self._pending, None
        if msg is not None:
            try:
                xyz, colors = points_for_view(msg)
                self.scene.show_points(xyz, colors)
            except Exception as e:  # noqa: BLE001 - a malformed message must not end the viewer
                self._reject("points", _reason(e))
            else:
                t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
                self._status.content = (f"t = {t:.3f} s, {len(xyz)} points, "
                                        f"{self.scene.fracture_count} recent fractures")
                if self.scene.clouds_shown == 1:
                    self.get_logger().info(f"first cloud: {len(xyz)} points in frame '{msg.header.frame_id}'")
        self.scene.expire()


def _reason(error: Exception) -> str:
    """The reason of a rejection: the message of a ValueError (the decoders' own), else the
    exception type too."""
    return str(error) if type(error) is ValueError else f"{type(error).__name__}: {error}"


def _parse(argv):
    ap = argparse.ArgumentParser(prog="csm_view", description="A live 3D view of the csm_node stream "
                                 "in a web browser (viser), for machines without RViz.")
    ap.add_argument("--host", default="127.0.0.1", help="address the web server binds to (default 127.0.0.1)")
    ap.add_argument("--port", type=int, default=8080,
                    help="web server port (default 8080; the next free one if taken; 0 picks any)")
    ap.add_argument("--rate", type=float, default=30.0, help="most cloud redraws per second (default 30)")
    ap.add_argument("--point-size", type=float, default=None,
                    help="point size [m] (default: the particle spacing estimated from the first cloud)")
    ap.add_argument("--fracture-lifetime", type=float, default=2.0,
                    help="how long a fracture location is shown [s] (default 2)")
    ap.add_argument("--up", choices=sorted(UP_AXES), default="+y", help="scene up direction (default +y)")
    opts = ap.parse_args(argv)
    if not opts.rate > 0.0:
        ap.error("--rate must be > 0")
    if opts.point_size is not None and not opts.point_size > 0.0:
        ap.error("--point-size must be > 0")
    if not opts.fracture_lifetime >= 0.0:
        ap.error("--fracture-lifetime must be >= 0")
    return opts


def main(args=None) -> None:
    """Console entry point `csm_view` (clean exit on Ctrl-C and SIGTERM)."""
    import viser
    from rclpy.utilities import remove_ros_args

    argv = sys.argv if args is None else list(args)
    opts = _parse(remove_ros_args(argv)[1:])
    replaced = keep_discovery_local()
    rclpy.init(args=argv)
    server = node = None
    code = 0
    try:
        server = viser.ViserServer(host=opts.host, port=opts.port, label="csm_view", verbose=False)
        scene = ViewScene(server, up=opts.up, point_size=opts.point_size,
                          fracture_lifetime=opts.fracture_lifetime)
        node = ViewerNode(scene, rate=opts.rate)
        if replaced:
            node.get_logger().info(f"{VARIABLE} was '{replaced}'; the viewer keeps discovery on LOCALHOST")
        node.get_logger().info(f"serving http://{server.get_host()}:{server.get_port()} "
                               f"(points from {node.resolve_topic_name('points')})")
        if opts.host not in LOOPBACK:
            node.get_logger().warning(f"--host {opts.host}: the view is reachable from other machines")
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception as e:  # noqa: BLE001 - e.g. the address cannot be bound
        if rclpy.ok():
            rclpy.logging.get_logger(NODE_NAME).fatal(f"{type(e).__name__}: {e}")
            code = 1
    finally:
        if node is not None:
            node.destroy_node()
        if server is not None:
            server.stop()
        rclpy.try_shutdown()
    if code:
        sys.exit(code)


if __name__ == "__main__":
    main()
