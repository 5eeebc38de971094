"""`csm_view` without a browser: decoding, colours, marker shapes, camera framing, and the scene
state on a real in-process viser server (the browser test is test_ros_view_browser.py)."""

import numpy as np
import pytest
from builtin_interfaces.msg import Duration
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header
from visualization_msgs.msg import Marker, MarkerArray

from csm_ros.ros import markers as mk
from csm_ros.ros.discovery import VARIABLE, keep_discovery_local
from csm_ros.ros.pointcloud import FRAGMENT_PALETTE, array_to_cloud, fracture_events_to_cloud, points_to_cloud
from csm_ros.view.colors import FALLBACK_RGB, fragment_colors, point_colors
from csm_ros.view.decode import fracture_locations, points_for_view
from csm_ros.view.scene import FRACTURE_RADIUS_SCALE, UP_AXES, ViewScene, camera_for, point_size_for
from csm_ros.view.shapes import Delete, Shape, is_expired, marker_actions, marker_to_shape


def _cloud(n=50, seed=0, fragments=3):
    rng = np.random.default_rng(seed)
    pos = rng.normal(size=(n, 3)).astype(np.float32)
    frag = rng.integers(0, fragments, n).astype(np.int32)
    return pos, frag, points_to_cloud(Header(frame_id="world"), pos, frag, np.zeros(n, np.int32),
                                      np.zeros(n, np.float32))


def _hex(rgb):
    return (int(rgb[0]) << 16) | (int(rgb[1]) << 8) | int(rgb[2])


# -- colours and decoding --------------------------------------------------------------------------
def test_fragment_colors_are_the_palette_and_wrap():
    frag = np.array([0, 1, 11, 12, 25, -1])
    rgb = fragment_colors(frag)
    assert rgb.dtype == np.uint8 and rgb.shape == (6, 3)
    assert [_hex(c) for c in rgb] == [int(FRAGMENT_PALETTE[i]) for i in (0, 1, 11, 0, 1, 11)]


def test_points_for_view_matches_the_published_rgb():
    pos, frag, msg = _cloud()
    xyz, rgb = points_for_view(msg)
    assert xyz.dtype == np.float32 and rgb.dtype == np.uint8
    np.testing.assert_array_equal(xyz, pos)
    np.testing.assert_array_equal(rgb, fragment_colors(frag))
    # the same colours as the cloud's own rgb field (what RViz's RGB8 shows)
    from csm_ros.ros.pointcloud import cloud_to_array, unpack_rgb
    np.testing.assert_array_equal(rgb, unpack_rgb(cloud_to_array(msg)["rgb"]))


def test_colors_without_fragment_use_rgb_then_fallback():
    pts = np.zeros(4, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")]))
    pts["rgb"] = [0x112233, 0x445566, 0, 0xFFFFFF]
    only_rgb = np.zeros(4, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<f4")]))
    only_rgb["rgb"] = pts["rgb"].view("<f4")
    assert [_hex(c) for c in point_colors(only_rgb)] == [0x112233, 0x445566, 0, 0xFFFFFF]
    plain = np.zeros(3, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")]))
    assert (point_colors(plain) == np.array(FALLBACK_RGB, np.uint8)).all()
    odd = np.zeros(3, np.dtype([("x", "<f4"), ("fragment", "<i4", (2,)), ("rgb", "<f8")]))  # not usable
    assert point_colors(odd).shape == (3, 3) and (point_colors(odd) == np.array(FALLBACK_RGB, np.uint8)).all()


def test_non_finite_points_are_left_out():
    pos, frag, _ = _cloud(10)
    pos[3, 1] = np.nan
    pos[7, 0] = np.inf
    msg = points_to_cloud(Header(), pos, frag, np.zeros(10, np.int32), np.zeros(10, np.float32))
    xyz, rgb = points_for_view(msg)
    keep = [i for i in range(10) if i not in (3, 7)]
    np.testing.assert_array_equal(xyz, pos[keep])
    np.testing.assert_array_equal(rgb, fragment_colors(frag[keep]))


def test_malformed_clouds_are_refused_with_a_reason():
    no_z = np.zeros(5, np.dtype([("x", "<f4"), ("y", "<f4"), ("fragment", "<i4")]))
    with pytest.raises(ValueError, match="no field z"):
        points_for_view(array_to_cloud(Header(), no_z))
    _, _, short = _cloud(20)
    short.data = bytes(short.data)[:100]
    with pytest.raises(ValueError, match="too few"):
        points_for_view(short)
    vector = np.zeros(3, np.dtype([("x", "<f4", (3,)), ("y", "<f4"), ("z", "<f4")]))
    vec_msg = array_to_cloud(Header(), np.zeros(3, np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4")])))
    vec_msg.fields[0].count, vec_msg.point_step = 3, vector.dtype.itemsize
    vec_msg.fields[1].offset, vec_msg.fields[2].offset = 12, 16
    vec_msg.row_step, vec_msg.data = vector.dtype.itemsize * 3, vector.tobytes()
    with pytest.raises(ValueError, match="field x has count 3"):
        points_for_view(vec_msg)
    bad = PointCloud2(height=1, width=1, point_step=4, row_step=4, data=b"\0\0\0\0")
    bad.fields = [PointField(name="x", offset=0, datatype=99, count=1)]
    with pytest.raises(ValueError, match="unknown datatype"):
        points_for_view(bad)


def test_fracture_locations():
    class E:
        def __init__(self, loc):
            self.location, self.normal, self.cluster, self.new_cluster, self.stretch = loc, (1, 0, 0), 1, 2, 1.5
    msg = fracture_events_to_cloud(Header(), [E((0.1, 0.2, 0.3)), E((1.0, np.nan, 0.0)), E((-1, 2, 3))])
    np.testing.assert_allclose(fracture_locations(msg), [[0.1, 0.2, 0.3], [-1, 2, 3]], rtol=1e-6)
    assert fracture_locations(fracture_events_to_cloud(Header(), [])).shape == (0, 3)


# -- markers -----------------------------------------------------------------------------------------
def test_marker_shapes_from_the_nodes_markers():
    h = Header(frame_id="world")
    disc = mk.fracture_marker(h, 4, (1.0, 2.0, 3.0), (1.0, 0.0, 0.0), size=0.2, lifetime=1.5)
    s = marker_to_shape(disc)
    assert (s.key, s.kind, s.rgb) == ("fractures/4", "cylinder", (230, 26, 26))
    np.testing.assert_allclose(s.position, (1, 2, 3))
    np.testing.assert_allclose(s.scale, (0.2, 0.2, 0.004))
    assert s.lifetime == pytest.approx(1.5) and s.opacity == pytest.approx(0.8)
    q = disc.pose.orientation
    np.testing.assert_allclose(s.wxyz, (q.w, q.x, q.y, q.z))
    assert marker_to_shape(mk.projectile_marker(h, 0, (0, 1, 0), 0.1)).kind == "sphere"
    plane = marker_to_shape(mk.plane_marker(h, 0, (0, -1, 0), (0, 1, 0), size=4.0))
    assert plane.kind == "box" and plane.lifetime == 0.0


def test_marker_actions_and_rejections():
    h = Header()
    ok = mk.projectile_marker(h, 1, (0, 0, 0), 0.5)
    nan = mk.projectile_marker(h, 2, (np.nan, 0, 0), 0.5)
    text = Marker(ns="labels", id=3, type=Marker.TEXT_VIEW_FACING, action=Marker.ADD)
    weird = Marker(ns="x", id=4, type=Marker.SPHERE, action=7)
    delete = Marker(ns=mk.NS_PROJECTILES, id=1, action=Marker.DELETE)
    actions, rejected = marker_actions(MarkerArray(markers=[mk.delete_all(h), ok, nan, text, weird, delete]))
    assert actions[0] == Delete(None) and isinstance(actions[1], Shape) and actions[2] == Delete("projectiles/1")
    assert len(actions) == 3 and len(rejected) == 3
    assert "non-finite" in rejected[0] and "not drawn" in rejected[1] and "unknown action" in rejected[2]
    zero_q = Marker(type=Marker.CUBE, action=Marker.ADD)  # all-zero orientation: identity, as RViz
    np.testing.assert_array_equal(marker_to_shape(zero_q).wxyz, (1, 0, 0, 0))


def test_is_expired():
    assert not is_expired(0.0, 0.0, 1e9)  # lifetime 0: forever
    assert not is_expired(2.0, 10.0, 11.9) and is_expired(2.0, 10.0, 12.0)


# -- framing -----------------------------------------------------------------------------------------
def test_point_size_is_the_spacing_of_a_filled_box():
    g = np.stack(np.meshgrid(*[np.arange(0, 1.0, 0.05)] * 3), -1).reshape(-1, 3)
    assert point_size_for(g) == pytest.approx(0.05, rel=0.1)
    sheet = g[g[:, 2] == 0.0]  # flat: the 1 % floor keeps it finite and positive
    assert 0.0 < point_size_for(sheet) < 0.05
    assert point_size_for(np.zeros((0, 3))) > 0 and point_size_for(np.zeros((5, 3))) > 0


@pytest.mark.parametrize("up", sorted(UP_AXES))
def test_camera_frames_the_cloud(up):
    rng = np.random.default_rng(1)
    xyz = rng.uniform(-0.5, 0.5, (200, 3)) * (2.0, 0.4, 0.4) + (3.0, -1.0, 0.5)
    position, look_at = camera_for(xyz, up)
    centre = 0.5 * (xyz.min(0) + xyz.max(0))
    np.testing.assert_allclose(look_at, centre)
    view = position - look_at
    radius = 0.5 * np.linalg.norm(xyz.max(0) - xyz.min(0))
    assert np.linalg.norm(view) * np.tan(np.deg2rad(37.5)) > radius  # the bounding sphere fits
    assert np.dot(view, UP_AXES[up]) > 0  # from above


# -- the scene on a real viser server ---------------------------------------------------------------
@pytest.fixture(scope="module")
def server():
    viser = pytest.importorskip("viser")
    s = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    yield s
    s.stop()


class Clock:
    t = 100.0

    def __call__(self):
        return self.t


def test_scene_points_fractures_and_markers(server):
    clock = Clock()
    scene = ViewScene(server, fracture_lifetime=2.0, clock=clock)
    pos, frag, msg = _cloud(100)
    scene.show_points(*points_for_view(msg))
    body = server.scene.get_handle_by_name("/body")
    np.testing.assert_array_equal(body.points, pos)
    np.testing.assert_array_equal(body.colors, fragment_colors(frag))
    assert scene.point_size == pytest.approx(point_size_for(pos))
    np.testing.assert_allclose(server.initial_camera.look_at, camera_for(pos)[1])
    moved = pos + 1.0  # same count: the handle is updated in place
    scene.show_points(moved, fragment_colors(frag))
    assert server.scene.get_handle_by_name("/body") is body
    np.testing.assert_array_equal(body.points, moved)
    fewer = moved[:60]  # particles removed: a new node
    scene.show_points(fewer, fragment_colors(frag[:60]))
    assert len(server.scene.get_handle_by_name("/body").points) == 60

    scene.add_fractures(np.array([[0.0, 0.0, 0.0]], np.float32))
    clock.t += 1.5
    scene.add_fractures(np.array([[1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], np.float32))
    assert scene.fracture_count == 3 and server.scene.get_handle_by_name("/fractures") is not None
    clock.t += 0.6  # the first is 2.1 s old
    scene.expire()
    assert scene.fracture_count == 2
    spheres = server.scene.get_handle_by_name("/fractures")
    np.testing.assert_array_equal(spheres.batched_positions, [[1, 0, 0], [2, 0, 0]])
    np.testing.assert_allclose(spheres.batched_scales, FRACTURE_RADIUS_SCALE * scene.point_size)
    clock.t += 2.0
    scene.expire()
    assert scene.fracture_count == 0 and server.scene.get_handle_by_name("/fractures") is None

    h = Header()
    disc = mk.fracture_marker(h, 0, (0, 0, 0), (0, 0, 1), lifetime=1.0)
    plane = mk.plane_marker(h, 0, (0, -1, 0), (0, 1, 0))
    ball = mk.projectile_marker(h, 0, (0, 1, 0), 0.1)
    scene.apply(marker_actions(MarkerArray(markers=[disc, plane, ball]))[0])
    assert scene.shape_keys == ["fractures/0", "planes/0", "projectiles/0"]
    assert server.scene.get_handle_by_name("/markers/planes/0") is not None
    ball.pose.position.y = 2.0  # the same key again: replaced, not duplicated
    scene.apply(marker_actions(MarkerArray(markers=[ball]))[0])
    np.testing.assert_allclose(server.scene.get_handle_by_name("/markers/projectiles/0").position, (0, 2, 0))
    clock.t += 1.0
    scene.expire()  # the disc's lifetime is over, the others have none
    assert scene.shape_keys == ["planes/0", "projectiles/0"]
    assert server.scene.get_handle_by_name("/markers/fractures/0") is None
    scene.apply([Delete("planes/0")])
    assert scene.shape_keys == ["projectiles/0"]
    scene.apply([Delete(None)])
    assert scene.shape_keys == [] and server.scene.get_handle_by_name("/markers/projectiles/0") is None


def test_keep_discovery_local():
    env = {}
    assert keep_discovery_local(env) is None and env[VARIABLE] == "LOCALHOST"
    env = {VARIABLE: "SUBNET"}
    assert keep_discovery_local(env) == "SUBNET" and env[VARIABLE] == "LOCALHOST"
    assert keep_discovery_local({VARIABLE: "LOCALHOST"}) is None


def test_lifetime_duration_fields():
    m = mk.fracture_marker(Header(), 0, (0, 0, 0), (0, 0, 1))
    m.lifetime = Duration(sec=3, nanosec=250_000_000)
    assert marker_to_shape(m).lifetime == pytest.approx(3.25)


def test_viewer_and_recorder_follow_namespace_and_remapping(server, tmp_path):
    import rclpy

    from csm_ros.ros.recording import DEFAULT_TOPICS, BagWriter, Recorder
    from csm_ros.view.viewer import ViewerNode

    ctx = rclpy.Context()
    rclpy.init(args=["--ros-args", "-r", "__ns:=/lab", "-r", "fracture_markers:=/other/markers"], context=ctx)
    bag = BagWriter(tmp_path / "bag")
    try:
        viewer = ViewerNode(ViewScene(server), context=ctx)
        assert {s.topic_name for s in viewer.subscriptions} == {"/lab/points", "/lab/fracture_events",
                                                                 "/other/markers"}
        recorder = Recorder(bag, DEFAULT_TOPICS, context=ctx)
        assert recorder.waiting | set(recorder.recording) == {
            "/lab/points", "/lab/fracture_events", "/other/markers", "/clock", "/diagnostics"}
        viewer.destroy_node()
        recorder.destroy_node()
    finally:
        bag.close()
        rclpy.try_shutdown(context=ctx)
