"""`csm_snapshot`: render the `points` cloud to a PNG (matplotlib, Agg backend; no display needed).

For users without RViz and for the README's pictures::

    csm_snapshot -o heart.png --view xy --color rgb --skip 60
    csm_snapshot -o lab.png --ros-args -r points:=/lab/points

It subscribes to ``points`` (relative, so ``-r __ns:=`` and remapping work), skips `--skip`
clouds, renders the next one and exits (status 1 if none arrived within `--timeout`).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np

from csm_ros.render import VIEWS, render_points

COLORS = ("rgb", "strain", "fragment", "cluster")


def render_cloud(points: np.ndarray, path: str, *, view: str = "xy", color: str = "rgb",
                 title: str | None = None, size_inches: float = 6.0, dpi: int = 100,
                 point_size: float | None = None) -> None:
    """Write a PNG of a decoded cloud (a structured array with x, y, z and the colour field)
    with `csm_ros.render.render_points`.

    Args:
        points: structured array as returned by `csm_ros.ros.pointcloud.cloud_to_array`.
        path: output file (.png).
        view: ``xy`` (front, y up), ``xz`` (top), ``yz`` (side) or ``3d``.
        color: ``rgb`` (the packed fragment colours), ``strain``, ``fragment`` or ``cluster``.
    """
    from csm_ros.ros.pointcloud import unpack_rgb

    if view not in VIEWS:
        raise ValueError(f"unknown view '{view}' (use {', '.join(VIEWS)})")
    if color not in COLORS:
        raise ValueError(f"unknown color '{color}' (use {', '.join(COLORS)})")
    names = points.dtype.names or ()
    xyz = np.stack([points["x"], points["y"], points["z"]], axis=-1).astype(np.float64) if len(points) \
        else np.zeros((0, 3))
    colors = values = None
    if color == "rgb" and "rgb" in names:
        colors = unpack_rgb(points["rgb"]).astype(np.float64) / 255.0
    elif color in names:
        values = np.asarray(points[color], np.float64)
    render_points(xyz, path, colors=colors, values=values, value_label=color,
                  cmap="viridis" if color == "strain" else "tab20", views=(view,), title=title,
                  size_inches=size_inches, dpi=dpi, point_size=point_size)


def _parse(argv):
    ap = argparse.ArgumentParser(prog="csm_snapshot", description=__doc__.splitlines()[0])
    ap.add_argument("-o", "--output", default="csm_snapshot.png", help="PNG file to write")
    ap.add_argument("--view", choices=sorted(VIEWS), default="xy", help="projection (default xy)")
    ap.add_argument("--color", choices=COLORS, default="rgb", help="colouring (default rgb: by fragment)")
    ap.add_argument("--skip", type=int, default=0, help="clouds to skip before the one rendered")
    ap.add_argument("--timeout", type=float, default=30.0, help="give up after this many seconds")
    ap.add_argument("--size", type=float, default=6.0, help="figure size [inches]")
    ap.add_argument("--dpi", type=int, default=100)
    return ap.parse_args(argv)


def main(args=None) -> None:
    """Console entry point `csm_snapshot`."""
    import time

    import rclpy
    from rclpy.executors import ExternalShutdownException
    from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
    from rclpy.utilities import remove_ros_args
    from sensor_msgs.msg import PointCloud2

    from csm_ros.ros.pointcloud import cloud_to_array

    argv = sys.argv if args is None else list(args)
    opts = _parse(remove_ros_args(argv)[1:])
    rclpy.init(args=argv)
    node = rclpy.create_node("csm_snapshot")
    got: list = []
    seen = [0]

    def on_cloud(msg):
        seen[0] += 1
        if seen[0] > opts.skip and not got:
            got.append(msg)

    qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE)
    node.create_subscription(PointCloud2, "points", on_cloud, qos)
    code = 0
    try:
        deadline = time.monotonic() + opts.timeout
        while not got and time.monotonic() < deadline:
            rclpy.spin_once(node, timeout_sec=0.1)
        if got:
            msg = got[0]
            t = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            topic = node.resolve_topic_name("points")
            render_cloud(cloud_to_array(msg), opts.output, view=opts.view, color=opts.color,
                         title=f"{topic}  t = {t:.3f} s  ({msg.width} points)", size_inches=opts.size,
                         dpi=opts.dpi)
            node.get_logger().info(f"wrote {opts.output} ({msg.width} points, t = {t:.3f} s)")
        else:
            node.get_logger().error(f"no cloud on {node.resolve_topic_name('points')} within {opts.timeout} s")
            code = 1
    except (KeyboardInterrupt, ExternalShutdownException):
        code = 130
    finally:
        node.destroy_node()
        rclpy.try_shutdown()
    if code:
        sys.exit(code)


if __name__ == "__main__":
    main()
