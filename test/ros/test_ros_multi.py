"""Config files, namespacing and shutdown: more than one `csm_node` process."""

from __future__ import annotations

import signal

import pytest
import rclpy
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import PointCloud2
from std_srvs.srv import SetBool

from csm_ros.ros.parameters import validate_parameter
from csm_ros.spec.params import SPEC_BY_NAME
from ros_testing import REPO, Client, NodeProcess, node_command, process_alive
from scene_files import write_tiny_scene

CONFIGS = sorted((REPO / "config").glob("*.yaml"))


def _node_parameters(args: list[str]) -> dict:
    ctx = rclpy.Context()
    rclpy.init(args=args, context=ctx)
    try:
        node = Node("csm_node", context=ctx, automatically_declare_parameters_from_overrides=True)
        try:
            return node.get_parameters_by_prefix("")
        finally:
            node.destroy_node()
    finally:
        rclpy.try_shutdown(context=ctx)


def file_parameters(path, namespace: str | None = None) -> dict:
    """What rclpy reads from a params file for a node named csm_node (in `namespace`), without
    the parameters rclpy declares on every node."""
    ns = ["-r", f"__ns:={namespace}"] if namespace else []
    builtin = _node_parameters(["--ros-args", *ns])
    params = _node_parameters(["--ros-args", "--params-file", str(path), *ns])
    return {n: p for n, p in params.items() if n not in builtin}


def test_a_config_per_bundled_scene():
    from csm_ros.scenes import list_scenes
    assert sorted(p.stem for p in CONFIGS) == sorted(list_scenes())


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: p.name)
def test_config_loads(config):
    from csm_ros.scenes import load_scene
    params = file_parameters(config)
    assert params, f"{config.name} sets no parameters for csm_node"
    assert file_parameters(config, "/lab/left").keys() == params.keys()  # matches in any namespace
    for name, p in params.items():
        assert name in SPEC_BY_NAME, f"{config.name}: unknown parameter {name}"
        validate_parameter(p)  # type and range, with the node's reason on failure
    assert params["scene"].value == config.stem
    assert load_scene(params["scene"].value).particle_count > 0


def test_node_runs_with_bundled_config():
    """config/bar.yaml reaches the node; precedence: defaults < scene file < params file < -p."""
    from csm_ros.scenes import load_scene
    scene = load_scene("bar")
    proc = NodeProcess(node_command("--params-file", str(REPO / "config" / "bar.yaml"), "-r", "__ns:=/cfg",
                                    "-p", "solver.device:=cpu", "-p", "output.frame_id:=lab"))
    client = None
    try:
        assert proc.wait_output("particles", 120), proc.output()
        client = Client("csm_test_cfg")
        values = client.get_parameters("/cfg/csm_node", ["scene", "impulse.radius", "projectile.radius",
                                                         "solver.constraint_iterations", "output.frame_id",
                                                         "solver.device"])
        assert values == {"scene": "bar", "impulse.radius": 0.3, "projectile.radius": 0.15,
                          "solver.constraint_iterations": scene.params["solver.constraint_iterations"],
                          "output.frame_id": "lab", "solver.device": "cpu"}
        msg = client.listen(PointCloud2, "/cfg/points").latest(60)
        assert msg.header.frame_id == "lab" and msg.width == scene.particle_count
    finally:
        if client:
            client.close()
        rc = proc.stop(signal.SIGTERM)
        proc.kill()
    assert rc == 0, proc.output()[-3000:]


def test_bad_start_parameter_exits_with_reason(tmp_path):
    scene = write_tiny_scene(tmp_path / "tiny.yaml")
    proc = NodeProcess(node_command("-p", f"scene:={scene}", "-p", "solver.dt:=5.0"))
    try:
        proc.proc.wait(120)
    finally:
        proc.kill()
    assert proc.proc.returncode != 0
    assert "solver.dt" in proc.output()


def test_two_namespaces_without_crosstalk(tmp_path):
    a_scene = write_tiny_scene(tmp_path / "a.yaml")
    b_scene = write_tiny_scene(tmp_path / "b.yaml", size=(0.6, 0.2, 0.2))
    a = NodeProcess(node_command("-r", "__ns:=/a", "-p", f"scene:={a_scene}", "-p", "output.frame_id:=a_world",
                                 "-r", "/clock:=/a/clock"))
    b = NodeProcess(node_command("-r", "__ns:=/b", "-p", f"scene:={b_scene}", "-p", "output.frame_id:=b_world",
                                 "-p", "output.publish_clock:=false"))
    client = None
    try:
        assert a.wait_output("particles", 120), a.output()
        assert b.wait_output("particles", 120), b.output()
        client = Client("csm_test_multi")
        pa, pb = client.listen(PointCloud2, "/a/points"), client.listen(PointCloud2, "/b/points")
        root = client.listen(PointCloud2, "/points")
        clock, a_clock = client.listen(Clock, "/clock"), client.listen(Clock, "/a/clock")
        ma, mb = pa.latest(60), pb.latest(60)
        assert ma.header.frame_id == "a_world" and mb.header.frame_id == "b_world"
        assert ma.width != mb.width
        assert all(m.header.frame_id == "a_world" for m in pa.messages)
        assert all(m.header.frame_id == "b_world" for m in pb.messages)
        a_clock.wait(timeout=10)
        # pausing a leaves b running
        r = client.call(SetBool, "/a/csm_node/pause", SetBool.Request(data=True))
        assert r.success
        import time
        time.sleep(0.3)
        na, nb = len(pa.messages), len(pb.messages)
        time.sleep(1.0)
        assert len(pb.messages) > nb + 5
        assert len({(m.header.stamp.sec, m.header.stamp.nanosec) for m in pa.messages[na:]}) <= 1
        assert not root.messages and not clock.messages
    finally:
        if client:
            client.close()
        rc_a = a.stop(signal.SIGINT)
        rc_b = b.stop(signal.SIGTERM)
        a.kill()
        b.kill()
    assert rc_a == 0, a.output()[-3000:]
    assert rc_b == 0, b.output()[-3000:]
    assert not process_alive(a.pid) and not process_alive(b.pid)


def test_callback_failing_during_shutdown_is_a_clean_exit():
    """SIGTERM shuts the context down while a timer callback may still call rcl: exit 0, not 1."""
    from std_msgs.msg import String

    from csm_ros.ros.node import exit_code_for

    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = Node("csm_shutdown_probe", context=ctx)
    pub = node.create_publisher(String, "probe", 1)
    assert exit_code_for(RuntimeError("a real failure"), ctx) == 1
    ctx.try_shutdown()  # what the signal handler does
    with pytest.raises(Exception) as raised:  # the diagnostics timer's call in the failed CI run
        pub.get_subscription_count()
    assert "context" in str(raised.value)
    assert exit_code_for(raised.value, ctx) == 0
    node.destroy_node()
