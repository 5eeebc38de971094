"""`csm_node` and `csm_gripper` take only ROS arguments: ``--help`` prints usage instead of
starting the node, any other argument is refused with the reason (csm_ros/ros/entry.py)."""

from __future__ import annotations

import subprocess
import sys

import pytest

from csm_ros.ros.entry import ros_only_arguments
from ros_testing import REPO


def test_ros_arguments_pass_through_unchanged(tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("/**:\n  ros__parameters:\n    scene: bar\n")
    argv = ["csm_node", "--ros-args", "-p", "scene:=bar", "-r", "__ns:=/lab", "--params-file", str(params)]
    assert ros_only_arguments("csm_node", "d", argv) == argv


@pytest.mark.parametrize("argv", [["csm_gripper", "--bogus"], ["csm_gripper", "extra", "--ros-args", "-p", "a:=1"]])
def test_other_arguments_are_refused_with_the_reason(argv, capsys):
    with pytest.raises(SystemExit) as exc:
        ros_only_arguments("csm_gripper", "d", argv)
    assert exc.value.code == 2
    assert f"unrecognized arguments: {argv[1]}" in capsys.readouterr().err


def test_node_help_prints_usage_and_starts_nothing():
    """The real entry point: ``csm_node --help`` (``ros2 run csm_ros csm_node --help``) exits 0
    with the usage and the --ros-args hint, before any scene loads."""
    run = subprocess.run([sys.executable, "-m", "csm_ros.ros.node", "--help"], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0, run.stderr
    assert run.stdout.startswith("usage: csm_node") and "--ros-args" in run.stdout
    assert "particles" not in run.stdout + run.stderr
    bad = subprocess.run([sys.executable, "-m", "csm_ros.ros.node", "--bogus", "--ros-args", "-p", "scene:=bar"],
                         cwd=REPO, capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "unrecognized arguments: --bogus" in bad.stderr, bad.stderr
