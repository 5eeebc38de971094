"""Command lines of the nodes that take only ROS arguments (`csm_node`, `csm_gripper`).

What is left of the command line once rclpy's own arguments (after ``--ros-args``) are taken out
must be empty: ``-h`` / ``--help`` prints a usage line and exits 0 (instead of starting the node),
anything else exits 2 with the reason.
"""

from __future__ import annotations

import argparse
import sys

EPILOG = ("ROS arguments follow --ros-args, e.g. --ros-args -p scene:=bar --params-file p.yaml -r __ns:=/lab "
          "(parameters: docs/NODE.md, or `ros2 param list` on the running node)")


def ros_only_arguments(prog: str, description: str, args: list[str] | None = None) -> list[str]:
    """The command line (``sys.argv`` when `args` is None, program name first) for ``rclpy.init``,
    after refusing any argument that is not a ROS argument (module docstring)."""
    from rclpy.utilities import remove_ros_args

    argv = sys.argv if args is None else list(args)
    parser = argparse.ArgumentParser(prog=prog, description=description, epilog=EPILOG)
    parser.parse_args(remove_ros_args(argv)[1:])
    return argv
