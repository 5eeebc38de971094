"""`csm_record`: the bag writer on its own (both storages, read back with rosbags), its QoS and
hash conversions, and a few seconds recorded from the real node."""

from __future__ import annotations

import signal
import sys
import time
from datetime import datetime

import numpy as np
import pytest
import yaml
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import serialize_message
from rclpy.type_hash import TypeHash
from rosgraph_msgs.msg import Clock
from std_msgs.msg import Header

from csm_ros.ros.pointcloud import points_to_cloud
from csm_ros.ros.recording import (BAG_VERSION, BagWriter, default_output, subscription_qos, to_bag_qos,
                                   type_hash_string)
from ros_testing import Client, NodeProcess, running_node
from scene_files import write_tiny_scene

rosbags = pytest.importorskip("rosbags")
from rosbags.rosbag2 import Reader  # noqa: E402
from rosbags.typesys import Stores, get_typestore  # noqa: E402

JAZZY = get_typestore(Stores.ROS2_JAZZY)
DT = 1.0 / 60.0


def read_bag(path):
    """{topic: [(bag timestamp [ns], deserialised message), ...]}, the connections and the
    metadata of a bag."""
    out: dict[str, list] = {}
    with Reader(path) as reader:
        for conn, t, raw in reader.messages():
            out.setdefault(conn.topic, []).append((t, JAZZY.deserialize_cdr(raw, conn.msgtype)))
        conns = {c.topic: c for c in reader.connections}
    meta = yaml.safe_load((path / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    return out, conns, meta


def t_of(stamp) -> float:
    return stamp.sec + 1e-9 * stamp.nanosec


# -- the writer on its own ---------------------------------------------------------------------------
@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_writer_round_trip(tmp_path, storage, monkeypatch):
    monkeypatch.delenv("ROS_DISTRO", raising=False)
    rng = np.random.default_rng(0)
    pos = rng.normal(size=(40, 3)).astype(np.float32)
    frag = rng.integers(0, 3, 40).astype(np.int32)
    clouds = []
    for k in range(3):
        h = Header(frame_id="world")
        h.stamp.sec, h.stamp.nanosec = k, 5
        clouds.append(points_to_cloud(h, pos + k, frag, frag, np.zeros(40, np.float32)))
    qos = to_bag_qos(QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=2, reliability=ReliabilityPolicy.RELIABLE))
    bag = BagWriter(tmp_path / "bag", storage)
    digest = bag.add_topic("/points", "sensor_msgs/msg/PointCloud2", [qos])
    bag.add_topic("/clock", "rosgraph_msgs/msg/Clock")
    for k, msg in enumerate(clouds):
        bag.write("/points", 1000 + k, serialize_message(msg))
        bag.write("/clock", 1000 + k, serialize_message(Clock(clock=msg.header.stamp)))
    bag.close()
    bag.close()  # idempotent
    assert bag.counts == {"/points": 3, "/clock": 3}
    other = BagWriter(tmp_path / "other", storage)
    try:
        with pytest.raises(ValueError, match="not in the ROS 2 Jazzy type store"):
            other.add_topic("/x", "no_such_pkg/msg/Thing")
    finally:
        other.close()

    messages, conns, meta = read_bag(tmp_path / "bag")
    assert meta["version"] == BAG_VERSION and meta["storage_identifier"] == storage
    assert meta["custom_data"] == {"recorded_by": "csm_record"}
    assert meta["ros_distro"] == "jazzy"  # (the library writes its own name there)
    if storage == "sqlite3":
        import sqlite3
        (db,) = (tmp_path / "bag").glob("*.db3")
        with sqlite3.connect(db) as conn:
            assert conn.execute("SELECT ros_distro FROM schema").fetchall() == [("jazzy",)]
            (stored,) = conn.execute("SELECT metadata FROM metadata").fetchone()
            assert "ros_distro: jazzy" in stored
    assert conns["/points"].digest == digest == JAZZY.hash_rihs01("sensor_msgs/msg/PointCloud2")
    assert conns["/points"].ext.serialization_format == "cdr"
    assert conns["/points"].ext.offered_qos_profiles == [qos]
    assert [t for t, _ in messages["/points"]] == [1000, 1001, 1002]
    for (_, got), sent in zip(messages["/points"], clouds):
        assert (got.width, got.point_step, got.header.frame_id) == (sent.width, sent.point_step, "world")
        assert [f.name for f in got.fields] == [f.name for f in sent.fields]
        assert bytes(got.data) == bytes(sent.data)
    assert [t_of(m.clock) for _, m in messages["/clock"]] == pytest.approx([0, 1, 2], abs=1e-8)


def test_qos_and_hash_conversions():
    q = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=7, reliability=ReliabilityPolicy.BEST_EFFORT,
                   durability=DurabilityPolicy.TRANSIENT_LOCAL, deadline=Duration(seconds=1, nanoseconds=5))
    b = to_bag_qos(q)
    assert (b.history.name, b.depth, b.reliability.name, b.durability.name) == \
        ("KEEP_LAST", 7, "BEST_EFFORT", "TRANSIENT_LOCAL")
    assert (b.deadline.sec, b.deadline.nsec) == (1, 5)
    reliable = QoSProfile(depth=2, reliability=ReliabilityPolicy.RELIABLE)
    assert subscription_qos([reliable]).reliability == ReliabilityPolicy.RELIABLE
    assert subscription_qos([reliable, q]).reliability == ReliabilityPolicy.BEST_EFFORT
    assert subscription_qos([q]).durability == DurabilityPolicy.TRANSIENT_LOCAL
    assert subscription_qos([q, reliable]).durability == DurabilityPolicy.VOLATILE
    assert type_hash_string(TypeHash(version=1, value=bytes(range(32)))) == "RIHS01_" + bytes(range(32)).hex()
    assert type_hash_string(TypeHash()) == ""
    assert default_output(datetime(2026, 1, 2, 3, 4, 5)) == "csm_2026_01_02-03_04_05"


def test_refuses_an_existing_output(tmp_path):
    proc = NodeProcess([sys.executable, "-m", "csm_ros.ros.recording", "-o", str(tmp_path)])
    try:
        proc.proc.wait(60)
    finally:
        proc.kill()
    assert proc.proc.returncode != 0 and "exists already" in proc.output()


def test_sigterm_closes_the_bag(tmp_path):
    out = tmp_path / "bag"
    proc = NodeProcess([sys.executable, "-m", "csm_ros.ros.recording", "-o", str(out), "--topics", "nothing_here"])
    try:
        assert proc.wait_output("writing", 60), proc.output()
        rc = proc.stop(signal.SIGTERM)
    finally:
        proc.kill()
    assert rc == 0, proc.output()
    assert "never published: /nothing_here" in proc.output()
    messages, conns, meta = read_bag(out)  # a complete, empty bag
    assert messages == {} and conns == {} and meta["message_count"] == 0


# -- recording the real node ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def node(tmp_path_factory):
    scene = write_tiny_scene(tmp_path_factory.mktemp("scenes") / "tiny.yaml")
    yield from running_node("-p", f"scene:={scene}", "-p", "solver.device:=cpu")


def test_records_the_node(node, tmp_path):
    out = tmp_path / "run"
    rec = NodeProcess([sys.executable, "-m", "csm_ros.ros.recording", "-o", str(out), "--duration", "8"])
    try:
        rec.proc.wait(60)
    finally:
        rec.kill()
    assert rec.proc.returncode == 0, rec.output()
    client = Client("csm_record_test_client")
    try:  # the type hash each live publisher advertises (what rclpy's Jazzy type support says)
        published = {}
        for topic in ("/points", "/clock", "/diagnostics"):
            deadline = time.monotonic() + 20
            while not (infos := client.node.get_publishers_info_by_topic(topic)) and time.monotonic() < deadline:
                time.sleep(0.1)
            published[topic] = {type_hash_string(i.topic_type_hash) for i in infos}
    finally:
        client.close()

    messages, conns, meta = read_bag(out)
    assert meta["version"] == BAG_VERSION and meta["storage_identifier"] == "mcap"
    assert {"/points", "/clock", "/diagnostics", "/fracture_events", "/fracture_markers"} <= set(conns)
    for topic, hashes in published.items():
        assert hashes == {conns[topic].digest}, topic
        assert conns[topic].ext.offered_qos_profiles, topic
    points = [m for _, m in messages["/points"]]
    diags = [(t, {kv.key: kv.value for s in m.status for kv in s.values}) for t, m in messages["/diagnostics"]]
    assert len(diags) >= 2  # 1 Hz over about 8 s (a loaded machine starts the node's timers late)

    # every cloud the node published while recording is in the bag (the recorder was its only
    # subscriber); the count between two diagnostics matches the node's own counter
    (t0, d0), (t1, d1) = diags[0], diags[-1]
    between = sum(1 for t, _ in messages["/points"] if t0 < t <= t1)
    published_between = int(d1["clouds_published"]) - int(d0["clouds_published"])
    assert published_between > 0 and abs(between - published_between) <= 3, (between, published_between)
    steps_per_s = float(d1["steps_per_second"])
    assert len(points) >= 0.5 * steps_per_s * 3.0  # about 4 s at the node's step rate

    particles = int(d1["particles"])
    stamps = np.array([t_of(m.header.stamp) for m in points])
    assert np.all(np.diff(stamps) > 0)  # increasing simulation time ...
    steps = np.diff(stamps) / DT
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-3)  # ... in whole steps
    for m in points:
        assert (m.height, m.width, m.header.frame_id) == (1, particles, "world")
        assert [f.name for f in m.fields] == ["x", "y", "z", "fragment", "cluster", "strain", "rgb"]
        assert len(m.data) == m.width * m.point_step == m.width * 28
    bag_times = [t for t, _ in messages["/points"]]
    assert bag_times == sorted(bag_times)
    clock = [t_of(m.clock) for _, m in messages["/clock"]]
    assert len(clock) >= len(points) - 2 and np.all(np.diff(clock) > 0)


def test_a_sqlite3_recording_spans_its_duration(node, tmp_path):
    """--duration counts from when the subscriptions matched, so the bag spans it (it used to
    count from start-up: 2.4 s of 4 were kept)."""
    out = tmp_path / "short"
    rec = NodeProcess([sys.executable, "-m", "csm_ros.ros.recording", "-o", str(out), "--duration", "4",
                       "--storage", "sqlite3", "--topics", "points", "/clock"])
    try:
        rec.proc.wait(60)
    finally:
        rec.kill()
    assert rec.proc.returncode == 0, rec.output()
    messages, conns, meta = read_bag(out)
    assert meta["storage_identifier"] == "sqlite3"
    times = np.array([t for t, _ in messages["/clock"]]) * 1e-9
    assert times.max() - times.min() >= 3.5, (times.min(), times.max())
