"""The node's side of the non-finite policy (`Simulation` docstring, docs/NODE.md): the node
in this process (so the test can corrupt its state as a failing kernel would), a client node
on the same private context listening to /diagnostics and points."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import MultiThreadedExecutor
from rclpy.parameter import Parameter
from sensor_msgs.msg import PointCloud2

from csm_ros.ros.node import CsmNode
from csm_ros.ros.pointcloud import cloud_to_array
from scene_files import write_tiny_scene


@pytest.fixture()
def node_and_client(tmp_path):
    scene = write_tiny_scene(tmp_path / "tiny.yaml", fracture=False)
    ctx = rclpy.Context()
    rclpy.init(context=ctx)
    node = CsmNode(context=ctx, parameter_overrides=[Parameter("scene", value=str(scene)),
                                                     Parameter("solver.device", value="cpu")])
    client = rclpy.create_node("recovery_client", context=ctx)
    got = {"diag": [], "clouds": []}
    client.create_subscription(DiagnosticArray, "/diagnostics", got["diag"].append, 10)
    client.create_subscription(PointCloud2, "points", got["clouds"].append, 10)
    executor = MultiThreadedExecutor(context=ctx)
    executor.add_node(node)
    executor.add_node(client)
    spin = threading.Thread(target=executor.spin, daemon=True)
    spin.start()
    try:
        yield node, got
    finally:
        node.stop()
        executor.shutdown()
        node.destroy_node()
        client.destroy_node()
        rclpy.shutdown(context=ctx)
        spin.join(5)


def wait(predicate, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if predicate():
            return True
        time.sleep(0.02)
    return False


def test_a_nonfinite_state_is_restored_reported_and_the_change_reverted(node_and_client):
    node, got = node_and_client
    assert wait(lambda: node.sim.step_count > 10, 30)
    node.set_parameters([Parameter("material.stiffness", value=0.5)])
    assert wait(lambda: node.sim.params.material_stiffness == 0.5, 10)
    for _ in range(50):  # corrupt one velocity between steps, as a blown-up kernel would
        v = node.sim.state.particle_qd.numpy()
        v[0] = np.nan
        node.sim.state.particle_qd.assign(v)
        if wait(lambda: node.runner.snapshot.recoveries > 0, 0.5):
            break
    assert node.runner.snapshot.recoveries >= 1
    assert wait(lambda: node.get_parameter("material.stiffness").value == 1.0, 10), "ROS parameter not reverted"
    n = len(got["clouds"])
    assert wait(lambda: len(got["clouds"]) > n + 5, 10)
    assert all(np.isfinite(cloud_to_array(c)["x"]).all() for c in got["clouds"][n:])

    def error_reported():
        for msg in got["diag"]:
            s = msg.status[0]
            values = {kv.key: kv.value for kv in s.values}
            if s.level == DiagnosticStatus.ERROR and "non-finite" in s.message and int(values["nonfinite_recoveries"]) >= 1:
                # how far back it went: at least the failing step, at most the interval and the lead
                back_s, back_steps = float(values["last_recovery_back_s"]), int(values["last_recovery_back_steps"])
                dt = float(values["dt_s"])
                assert 1 <= back_steps and back_s == pytest.approx(back_steps * dt, rel=1e-3)
                assert back_s <= float(node.sim.params.solver_checkpoint_interval) + 5 * dt
                assert f"{back_steps} steps back" in s.message
                return True
        return False

    assert wait(error_reported, 5), [m.status[0].message for m in got["diag"]]
