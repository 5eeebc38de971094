"""Static files of the ROS layer: msg_examples parse into their message types and pass the
node's command validation; the snapshot renderer writes PNGs."""

from pathlib import Path

import numpy as np
import pytest
import yaml
from nav_msgs.msg import Odometry
from std_msgs.msg import Header, String

from csm_ros.ros import commands
from csm_ros.ros.pointcloud import cloud_to_array, points_to_cloud
from csm_ros.ros.snapshot import render_cloud
from ros_testing import REPO, set_message_fields

#: command topic -> (message type, validator) of every msg_examples file
EXAMPLES = {
    "impulse": (Odometry, lambda m: commands.impulse_from_odometry(m, frame_id="world", radius=0.1)),
    "projectile": (Odometry, lambda m: commands.projectile_from_odometry(m, frame_id="world", radius=0.1,
                                                                         momentum_scale=0.0)),
    "plane": (Odometry, lambda m: commands.plane_from_odometry(m, frame_id="world")),
    "interaction": (String, lambda m: commands.interaction_from_string(m.data)),
}


def test_one_example_per_command_topic():
    files = sorted(p.stem for p in (REPO / "msg_examples").glob("*.yaml"))
    assert files == sorted(EXAMPLES)


@pytest.mark.parametrize("topic", sorted(EXAMPLES))
def test_example_parses_and_validates(topic):
    msg_type, validate = EXAMPLES[topic]
    text = (REPO / "msg_examples" / f"{topic}.yaml").read_text()
    assert f"ros2 topic pub --once {topic} {msg_type.__module__.split('.')[0]}/msg/{msg_type.__name__}" in text
    msg = set_message_fields(msg_type(), yaml.safe_load(text))
    cmd = validate(msg)
    assert cmd is not None
    if topic == "interaction":  # the spec is valid for the solver's Control too
        from csm_ros.solver.commands.control import Control
        control = Control()
        assert control.add_spec(cmd.spec) == "twist" and control.get("twist").speed == 0.5
    if topic == "plane":
        assert cmd.name == "floor"
        np.testing.assert_allclose(cmd.normal, (0, 1, 0), atol=1e-9)


def test_set_message_fields_is_strict():
    with pytest.raises(ValueError, match="no field"):
        set_message_fields(Odometry(), {"pose": {"bogus": 1}})


@pytest.mark.parametrize("view", ["xy", "xz", "yz", "3d"])
@pytest.mark.parametrize("color", ["rgb", "strain"])
def test_render_cloud(tmp_path: Path, view, color):
    rng = np.random.default_rng(0)
    n = 500
    msg = points_to_cloud(Header(), rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 4, n).astype(np.int32),
                          np.zeros(n, np.int32), rng.random(n).astype(np.float32))
    out = tmp_path / f"{view}_{color}.png"
    render_cloud(cloud_to_array(msg), str(out), view=view, color=color, title="t")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000


def test_render_empty_cloud(tmp_path: Path):
    msg = points_to_cloud(Header(), np.zeros((0, 3), np.float32), np.zeros(0, np.int32), np.zeros(0, np.int32),
                          np.zeros(0, np.float32))
    render_cloud(cloud_to_array(msg), str(tmp_path / "e.png"))
    assert (tmp_path / "e.png").stat().st_size > 0
