"""`csm_view` in a real headless browser: the real node streams a tiny brittle bar, the viewer
serves it, Debian's Chromium (software WebGL) takes screenshots, and the test counts pixels in
the fragment and fracture colours. Skips when chromium is not installed (`.ci/run` installs it).
"""

from __future__ import annotations

import re
import shutil
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from nav_msgs.msg import Odometry
from sensor_msgs.msg import PointCloud2
from std_msgs.msg import Header
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import MarkerArray

from csm_ros.ros import markers as mk
from csm_ros.ros.pointcloud import FRAGMENT_PALETTE, array_to_cloud, cloud_to_array
from ros_testing import Client, NodeProcess, node_command, process_alive
from scene_files import write_tiny_scene

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
pytestmark = pytest.mark.skipif(CHROMIUM is None, reason="chromium is not installed (apt-get install chromium)")

#: Virtual time a page gets before its screenshot [ms]: connect, receive the scene, finish
#: viser's fade-in of new scene nodes (colours are exact only after it).
PAGE_TIME_MS = 10000


def palette_rgb(index: int) -> tuple[int, int, int]:
    v = int(FRAGMENT_PALETTE[index])
    return (v >> 16) & 0xFF, (v >> 8) & 0xFF, v & 0xFF


#: Chromium stays on this machine: no host name but 127.0.0.1 resolves (so the page must come
#: whole from the viewer) and its background services are off.
OFFLINE = ["--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1", "--disable-background-networking",
           "--disable-component-update", "--disable-sync", "--disable-domain-reliability", "--no-pings",
           "--disable-breakpad", "--no-first-run"]


def screenshot(url: str, path, profile) -> np.ndarray:
    """uint8 [H, W, 3] screenshot of `url` by headless Chromium with software WebGL."""
    cmd = [CHROMIUM, "--headless=new", "--no-sandbox", "--use-gl=angle", "--use-angle=swiftshader",
           "--enable-unsafe-swiftshader", f"--user-data-dir={profile}", *OFFLINE,
           "--window-size=800,600", f"--virtual-time-budget={PAGE_TIME_MS}", f"--screenshot={path}", url]
    proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=60)
    assert proc.returncode == 0 and path.exists(), proc.stdout[-2000:]
    import matplotlib.image as mpimg
    return np.round(mpimg.imread(str(path))[..., :3] * 255.0).astype(np.uint8)


def pixels(image: np.ndarray, rgb, *, max_fade: float = 0.6, tol: float = 6.0) -> int:
    """Number of pixels of colour `rgb` (uint8 [3]) or of it blended with the white page by at
    most `max_fade` (viser fades new scene nodes in): p = c + t (255 - c), 0 <= t <= max_fade,
    within `tol` per channel. The points are drawn unlit, so a shown point is exactly c."""
    p = image.reshape(-1, 3).astype(np.float64)
    c = np.asarray(rgb, np.float64)
    d = 255.0 - c
    t = (p - c) @ d / max(float(d @ d), 1e-9)  # least-squares fade of each pixel
    residual = np.abs(p - (c + t[:, None] * d))
    return int(((residual <= tol).all(axis=1) & (t >= -0.02) & (t <= max_fade)).sum())


def fracture_pixels(image: np.ndarray) -> int:
    """Number of pixels of the lit magenta (`FRACTURE_RGB`) fracture spheres: red and blue
    strong and alike, green far below both (no palette colour, no part of the page is so)."""
    r, g, b = (image[..., i].astype(np.int16) for i in range(3))
    return int(((r >= 100) & (b >= 100) & (np.abs(r - b) <= 40) & (g <= 0.45 * np.minimum(r, b))).sum())


@pytest.fixture(scope="module")
def scene_file(tmp_path_factory):
    return write_tiny_scene(tmp_path_factory.mktemp("scenes") / "tiny.yaml")


def _stop(proc: NodeProcess) -> int:
    try:
        return proc.stop(signal.SIGTERM)
    finally:
        proc.kill()


def test_browser_shows_the_body_its_fragments_and_fractures(scene_file, tmp_path):
    viewer = NodeProcess([sys.executable, "-m", "csm_ros.view.viewer", "--port", "0",
                          "--fracture-lifetime", "120"])
    node = client = None
    try:
        assert viewer.wait_output("serving http://", 60), viewer.output()
        url = re.search(r"serving (http://127\.0\.0\.1:\d+)", viewer.output()).group(1)  # localhost only

        # no stream: no body colour on the page
        empty = screenshot(url, tmp_path / "empty.png", tmp_path / "profile")
        body_rgb = palette_rgb(0)
        assert pixels(empty, body_rgb) < 100

        node = NodeProcess(node_command("-p", f"scene:={scene_file}", "-p", "solver.device:=cpu"))
        assert viewer.wait_output("first cloud", 120), node.output()[-3000:] + viewer.output()
        full = screenshot(url, tmp_path / "body.png", tmp_path / "profile")
        assert pixels(full, body_rgb) > 20 * max(pixels(empty, body_rgb), 100), "the body is not on the page"

        # a malformed cloud is refused with a reason; the viewer keeps running
        client = Client("csm_view_test_client")
        bad = np.zeros(4, np.dtype([("x", "<f4"), ("y", "<f4")]))
        client.publisher(PointCloud2, "fracture_events").publish(array_to_cloud(Header(), bad))
        nan_ball = mk.projectile_marker(Header(), 0, (float("nan"), 0.0, 0.0), 0.1)
        client.publisher(MarkerArray, "fracture_markers").publish(mk.marker_array([nan_ball]))
        assert viewer.wait_output("rejected a message on /fracture_events: cloud has no field z", 10), viewer.output()
        assert viewer.wait_output("rejected a message on /fracture_markers", 10), viewer.output()

        # tear the bar (as test_ros_node does), stepping the paused node until it is in pieces
        points = client.listen(PointCloud2, "points")
        events = client.listen(PointCloud2, "fracture_events")
        points.wait(timeout=20)  # connected
        assert client.call(SetBool, "/csm_node/pause", SetBool.Request(data=True)).success
        impulse = Odometry()
        impulse.header.frame_id = "world"
        impulse.pose.pose.position.x = 0.5
        impulse.pose.pose.orientation.w = 1.0
        impulse.twist.twist.linear.x = 5.0
        impulse.pose.covariance = [0.45] + [0.0] * 35
        client.publisher(Odometry, "impulse").publish(impulse)
        time.sleep(0.3)  # delivered before the next step
        for _ in range(120):
            n = len(points.messages)
            assert client.call(Trigger, "/csm_node/step").success
            cloud = points.wait(lambda m: len(m) > n, 10)[-1]
            if len(np.unique(cloud_to_array(cloud)["fragment"])) > 1:
                break
        else:
            pytest.fail("the bar did not break within 120 steps")
        assert any(len(cloud_to_array(e)) for e in events.wait(timeout=10))
        time.sleep(0.5)  # the viewer draws the last cloud
        torn = screenshot(url, tmp_path / "torn.png", tmp_path / "profile")
        assert pixels(torn, body_rgb) > 200
        assert pixels(torn, palette_rgb(1)) > 200, "the second fragment's colour is not on the page"
        assert fracture_pixels(torn) > 50 and fracture_pixels(full) < 10, "no fracture location on the page"
        assert process_alive(viewer.pid)
    finally:
        if client is not None:
            client.close()
        node_rc = _stop(node) if node is not None else 0
        viewer_rc = _stop(viewer)
    assert viewer_rc == 0, viewer.output()[-3000:]
    assert node_rc == 0, node.output()[-3000:]
