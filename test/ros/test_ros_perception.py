"""Perception outputs (issue 23): point layouts, surface-only clouds, the sensor_data preset,
output.points_rate, and the virtual depth camera's Image / CameraInfo / organized cloud.

The message conversions and parameter checks run without a ROS graph; the last tests start the
real node (a tiny bar on the CPU) and subscribe to its topics through rclpy.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
import warp as wp
from rclpy.parameter import Parameter
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, PointCloud2, PointField
from std_msgs.msg import Header

from csm_ros.ros.camera import camera_info_msg, depth_image_msg, organized_cloud_msg
from csm_ros.ros.parameters import validate_parameter
from csm_ros.ros.pointcloud import (FRAGMENT_PALETTE, POINT_DTYPE, POINT_LAYOUTS, cloud_to_array, narrow_points,
                                    pack_points, packed_points_to_cloud)
from csm_ros.ros.staging import CloudStaging
from csm_ros.runner.pacing import SimTimeGate
from csm_ros.solver.sensors.depth import CameraSpec
from csm_ros.spec.params import SimParams, ParamError, check_consistent, validate_value
from ros_testing import Client, running_node
from scene_files import write_tiny_scene

wp.init()
DEVICES = ["cpu"] + [f"cuda:{i}" for i in range(wp.get_cuda_device_count())]
NODE = "/csm_node"


# -- layouts ------------------------------------------------------------------------------------
@pytest.mark.parametrize("fields, names, step", [("xyz", ["x", "y", "z"], 12),
                                                 ("xyz_fragment", ["x", "y", "z", "fragment"], 16),
                                                 ("all", list(POINT_DTYPE.names), 28)])
def test_point_fields_choices(fields, names, step):
    rng = np.random.default_rng(1)
    n = 37
    full = pack_points(rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 5, n).astype(np.int32),
                       rng.integers(0, 9, n).astype(np.int32), rng.random(n).astype(np.float32))
    data = narrow_points(full.view(np.uint8), fields)
    msg = packed_points_to_cloud(Header(frame_id="world"), data, n, fields)
    assert [f.name for f in msg.fields] == names and msg.point_step == step
    assert msg.row_step == step * n and len(msg.data) == step * n and msg.height == 1 and msg.is_dense
    assert all(f.count == 1 for f in msg.fields)
    assert [f.offset for f in msg.fields] == [POINT_LAYOUTS[fields].fields[k][1] for k in names]
    back = cloud_to_array(msg)
    for k in names:
        assert np.array_equal(back[k], full[k])
    with pytest.raises(ValueError, match="points_fields"):
        narrow_points(full.view(np.uint8), "xyzrgb")


def test_organized_cloud_and_depth_image_messages():
    h, w = 3, 4
    depth = np.arange(h * w, dtype=np.float32).reshape(h, w) + 1.0
    depth[1, 2] = np.nan
    header = Header(frame_id="camera_depth_optical_frame")
    img = depth_image_msg(header, depth)
    assert (img.encoding, img.height, img.width, img.step, img.is_bigendian) == ("32FC1", h, w, 4 * w, 0)
    back = np.frombuffer(bytes(img.data), "<f4").reshape(h, w)
    assert np.array_equal(np.isnan(back), np.isnan(depth)) and np.array_equal(back[~np.isnan(back)], depth[~np.isnan(depth)])
    pts = np.stack([depth * 0.1, depth * 0.2, depth], -1)
    cloud = organized_cloud_msg(header, pts)
    assert (cloud.height, cloud.width, cloud.point_step, cloud.row_step) == (h, w, 12, 12 * w)
    assert not cloud.is_dense and [f.name for f in cloud.fields] == ["x", "y", "z"]
    arr = cloud_to_array(cloud)
    assert np.isnan(arr["z"][1 * w + 2]) and arr["z"][5] == depth.reshape(-1)[5]
    spec = CameraSpec(width=w, height=h, fx=10.0, fy=11.0, cx=1.5, cy=1.0)
    info = camera_info_msg(header, spec)
    assert info.distortion_model == "plumb_bob" and list(info.d) == [0.0] * 5
    assert list(info.k) == [10.0, 0.0, 1.5, 0.0, 11.0, 1.0, 0.0, 0.0, 1.0]
    assert list(info.p) == [10.0, 0.0, 1.5, 0.0, 0.0, 11.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
    assert (info.width, info.height) == (w, h) and list(info.r) == [1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0]


def test_sim_time_gate_keeps_the_mean_rate():
    gate = SimTimeGate()
    dt = 1.0 / 60.0
    times = [k * dt for k in range(1, 601)]
    due = [t for t in times if gate.due(t, 25.0)]
    assert len(due) == pytest.approx(250, abs=1)  # 10 s at 25 Hz, though 25 does not divide 60
    gaps = np.round(np.diff(due) / dt).astype(int)
    assert set(gaps) <= {2, 3}
    assert sum(gate.due(t, 1000.0) for t in times[:10]) == 10  # above the step rate: every step
    assert gate.due(0.0, 25.0)  # time went back (a reset): at once


@pytest.mark.parametrize("device", DEVICES)
def test_staging_keeps_only_the_surface(device, tmp_path):
    from csm_ros.scenes import load_scene
    from csm_ros.solver import Simulation, scene_params
    from csm_ros.solver.sensors.surface import SurfaceSelector
    scene = load_scene(str(write_tiny_scene(tmp_path / "tiny.yaml", size=(0.5, 0.3, 0.3))))
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": device}))
    staging = CloudStaging(FRAGMENT_PALETTE)
    staging.begin(sim)
    full = staging.finish().view(POINT_DTYPE).copy()
    flags = SurfaceSelector().flags(sim)
    staging.begin(sim, flags)
    surface = staging.finish().view(POINT_DTYPE)
    keep = flags.numpy()[:sim.particle_count] != 0
    assert 0 < len(surface) < len(full) and np.array_equal(surface, full[keep])
    xyz = np.stack([full["x"], full["y"], full["z"]], -1)
    lo, hi = xyz.min(0), xyz.max(0)
    inner = np.all((xyz > lo + 0.1) & (xyz < hi - 0.1), axis=1)  # more than two spacings inside
    assert inner.sum() > 0 and not np.any(keep & inner)


# -- parameters ---------------------------------------------------------------------------------
@pytest.mark.parametrize("name, bad, words", [
    ("output.points_rate", -1.0, "below the minimum"), ("output.points_rate", 1e4, "above the maximum"),
    ("output.points_rate", math.nan, "NaN"), ("output.points_fields", "xyzrgb", "not one of"),
    ("output.points_surface_only", 1, "boolean"), ("output.points_qos", "fast", "not one of"),
    ("camera.enabled", "yes", "boolean"), ("camera.rate", 0.0, "below the minimum"),
    ("camera.width", 0, "below the minimum"), ("camera.height", 5000, "above the maximum"),
    ("camera.width", 1.5, "integer"), ("camera.fx", 0.0, "below the minimum"), ("camera.fy", -3.0, "below"),
    ("camera.cx", math.inf, "above the maximum"), ("camera.cy", "1", "number"),
    ("camera.position", (0.0, 1.0), "3 numbers"), ("camera.position", (0.0, math.nan, 1.0), "NaN"),
    ("camera.orientation", (0.0, 0.0, 0.0, 0.0), "zero quaternion"),
    ("camera.orientation", (0.0, 0.0, 1.0), "4 numbers"), ("camera.orientation", (2.0, 0.0, 0.0, 0.0), "above"),
    ("camera.frame_id", 3, "string"), ("camera.near", 0.0, "below the minimum"),
    ("camera.far", 1e7, "above the maximum"), ("camera.organized_cloud", "true", "boolean"),
    ("camera.qos", "reliable", "not one of"),
])
def test_new_parameters_refuse_bad_values_with_a_reason(name, bad, words):
    with pytest.raises(ParamError, match=words) as exc:
        validate_value(name, bad)
    assert name in str(exc.value)


def test_new_parameters_accept_good_values_and_fit_together():
    assert validate_value("camera.orientation", [0, 0, 0, 2 ** -0.5 * 1.0]) == (0.0, 0.0, 0.0, 2 ** -0.5)
    assert validate_parameter(Parameter("camera.orientation", value=[0.5, 0.5, 0.5, 0.5])) == (0.5,) * 4
    with pytest.raises(ParamError, match="DOUBLE_ARRAY"):
        validate_parameter(Parameter("camera.orientation", value=[1, 0, 0, 0]))
    check_consistent(SimParams())
    with pytest.raises(ParamError, match="camera.near .* below camera.far"):
        check_consistent(SimParams().replace(**{"camera.near": 5.0, "camera.far": 2.0}))
    assert CameraSpec.from_params(SimParams()).orientation == (1.0, 0.0, 0.0, 0.0)


# -- the node -------------------------------------------------------------------------------------
CAMERA = {"camera.enabled": "true", "camera.width": "64", "camera.height": "48", "camera.fx": "60.0",
          "camera.fy": "60.0", "camera.cx": "32.0", "camera.cy": "24.0", "camera.rate": "5.0",
          "camera.organized_cloud": "true", "output.points_qos": "sensor_data",
          "output.points_fields": "xyz_fragment", "output.points_surface_only": "true", "output.points_rate": "10.0"}
SENSOR = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=5, reliability=ReliabilityPolicy.BEST_EFFORT)


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    return write_tiny_scene(tmp_path_factory.mktemp("scenes") / "tiny.yaml", fracture=False)


@pytest.fixture(scope="module")
def node(scene_file):
    args = ["-p", f"scene:={scene_file}", "-p", "solver.device:=cpu"]
    for k, v in CAMERA.items():
        args += ["-p", f"{k}:={v}"]
    yield from running_node(*args)


@pytest.fixture(scope="module")
def client(node):
    c = Client()
    yield c
    c.close()


def _t(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


def test_depth_image_and_camera_info_from_the_node(client, scene_file):
    images = client.listen(Image, "camera/depth/image")
    infos = client.listen(CameraInfo, "camera/depth/camera_info")
    organized = client.listen(PointCloud2, "camera/depth/points")
    imgs = images.wait(lambda m: len(m) >= 4, 90)
    img = imgs[-1]
    assert (img.encoding, img.width, img.height, img.step) == ("32FC1", 64, 48, 256)
    assert img.header.frame_id == "camera_depth_optical_frame"
    depth = np.frombuffer(bytes(img.data), "<f4").reshape(48, 64)
    # the bar (1 x 0.2 x 0.2 m about the origin) lies straight ahead of the camera at (0, 0, 3)
    assert np.isfinite(depth[24, 32]) and 2.85 < depth[24, 32] < 3.1  # within the bar's depth: 3 m -+ 0.1 m - r
    assert np.isnan(depth[0, 0]) and np.isnan(depth[47, 63])  # above and below the bar: nothing
    stamps = [_t(m.header.stamp) for m in imgs[-4:]]
    assert np.allclose(np.diff(stamps), 0.2, atol=1.5 / 60)  # camera.rate 5 Hz of simulated time
    info = infos.wait(lambda m: any(_t(i.header.stamp) == _t(img.header.stamp) for i in m), 20)[-1]
    assert info.distortion_model == "plumb_bob" and list(info.k)[:3] == [60.0, 0.0, 32.0]
    assert (info.width, info.height) == (64, 48)
    # the organized cloud of a step is that step's image: z = depth, NaN where it is NaN
    cloud = organized.wait(timeout=20)[-1]
    same = [m for m in images.wait(lambda m: any(_t(i.header.stamp) == _t(cloud.header.stamp) for i in m), 20)
            if _t(m.header.stamp) == _t(cloud.header.stamp)][-1]
    assert (cloud.height, cloud.width, cloud.point_step) == (48, 64, 12) and not cloud.is_dense
    assert cloud.header.frame_id == "camera_depth_optical_frame"
    z = cloud_to_array(cloud)["z"].reshape(48, 64)
    d = np.frombuffer(bytes(same.data), "<f4").reshape(48, 64)
    assert np.array_equal(np.isnan(z), np.isnan(d)) and np.array_equal(z[~np.isnan(z)], d[~np.isnan(d)])


def test_surface_cloud_sensor_qos_fields_and_rate(client, scene_file):
    from csm_ros.scenes import load_scene
    points = client.listen(PointCloud2, "points", SENSOR)  # best effort: the sensor_data preset
    msgs = points.wait(lambda m: len(m) >= 4, 60)
    msg = msgs[-1]
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
        ("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32), ("z", 8, PointField.FLOAT32),
        ("fragment", 12, PointField.INT32)]
    assert msg.point_step == 16 and len(msg.data) == 16 * msg.width
    n = load_scene(str(scene_file)).particle_count
    assert 0.3 * n < msg.width < n  # the surface: most of a thin bar, not its inside
    stamps = [_t(m.header.stamp) for m in msgs[-4:]]
    assert np.allclose(np.diff(stamps), 0.1, atol=1.5 / 60)  # output.points_rate 10 Hz of simulated time


def test_camera_images_counted_in_diagnostics(client):
    from diagnostic_msgs.msg import DiagnosticArray
    diagnostics = client.listen(DiagnosticArray, "/diagnostics")
    msg = diagnostics.wait(lambda m: len(m) >= 2, 20)[-1]
    (status,) = [st for st in msg.status if st.name.startswith(NODE + ":")]
    values = {kv.key: kv.value for kv in status.values}
    assert int(values["camera_images_published"]) >= 4  # (the image test before this one saw 4)


def test_camera_parameters_refused_together(client):
    (result,) = client.set_parameters(NODE, {"camera.near": 500.0})
    assert not result.successful and "camera.far" in result.reason
    (result,) = client.set_parameters(NODE, {"camera.orientation": [0.0, 0.0, 0.0, 0.0]})
    assert not result.successful and "quaternion" in result.reason
