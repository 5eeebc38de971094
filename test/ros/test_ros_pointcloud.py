"""PointCloud2 packing: fields, offsets, byte order, empty clouds, round trips."""

import sys

import numpy as np
import pytest
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from csm_ros.ros.pointcloud import (EVENT_DTYPE, FRAGMENT_PALETTE, POINT_DTYPE, array_to_cloud, cloud_to_array,
                                    events_to_array, fracture_events_to_cloud, fragment_rgb, point_fields,
                                    points_to_cloud, unpack_rgb)


def _columns(n, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)).astype(np.float32), rng.integers(0, 50, n).astype(np.int32),
            rng.integers(0, 1000, n).astype(np.int32), rng.random(n).astype(np.float32))


def test_point_layout_matches_design():
    fields = [(f.name, f.offset, f.datatype, f.count) for f in point_fields(POINT_DTYPE)]
    assert fields == [("x", 0, PointField.FLOAT32, 1), ("y", 4, PointField.FLOAT32, 1),
                      ("z", 8, PointField.FLOAT32, 1), ("fragment", 12, PointField.INT32, 1),
                      ("cluster", 16, PointField.INT32, 1), ("strain", 20, PointField.FLOAT32, 1),
                      ("rgb", 24, PointField.FLOAT32, 1)]
    assert POINT_DTYPE.itemsize == 28


def test_event_layout():
    names = [(f.name, f.offset) for f in point_fields(EVENT_DTYPE)]
    assert names == [("x", 0), ("y", 4), ("z", 8), ("nx", 12), ("ny", 16), ("nz", 20), ("cluster", 24),
                     ("new_cluster", 28), ("stretch", 32)]


def test_points_round_trip_exact():
    pos, frag, clu, strain = _columns(1000)
    header = Header(frame_id="world")
    header.stamp.sec, header.stamp.nanosec = 3, 500
    msg = points_to_cloud(header, pos, frag, clu, strain)
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 1000, 28, 28000)
    assert not msg.is_bigendian and msg.is_dense
    assert len(msg.data) == 28000
    assert msg.header.frame_id == "world" and msg.header.stamp.sec == 3
    back = cloud_to_array(msg)
    np.testing.assert_array_equal(np.stack([back["x"], back["y"], back["z"]], -1), pos)
    np.testing.assert_array_equal(back["fragment"], frag)
    np.testing.assert_array_equal(back["cluster"], clu)
    np.testing.assert_array_equal(back["strain"], strain)
    np.testing.assert_array_equal(unpack_rgb(back["rgb"]),
                                  unpack_rgb(fragment_rgb(frag)))


def test_bytes_are_little_endian_at_documented_offsets():
    pos = np.array([[1.0, 2.0, 3.0]], np.float32)
    msg = points_to_cloud(Header(), pos, np.array([7], np.int32), np.array([-2], np.int32),
                          np.array([0.5], np.float32))
    raw = bytes(msg.data)
    assert np.frombuffer(raw[0:12], "<f4").tolist() == [1.0, 2.0, 3.0]
    assert np.frombuffer(raw[12:16], "<i4")[0] == 7
    assert np.frombuffer(raw[16:20], "<i4")[0] == -2
    assert np.frombuffer(raw[20:24], "<f4")[0] == 0.5
    assert np.frombuffer(raw[24:28], "<u4")[0] == FRAGMENT_PALETTE[7]


def test_empty_cloud():
    msg = points_to_cloud(Header(), np.zeros((0, 3), np.float32), np.zeros(0, np.int32), np.zeros(0, np.int32),
                          np.zeros(0, np.float32))
    assert (msg.width, msg.height, msg.row_step, len(msg.data)) == (0, 1, 0, 0)
    assert [f.name for f in msg.fields] == list(POINT_DTYPE.names)
    back = cloud_to_array(msg)
    assert back.shape == (0,) and set(back.dtype.names) == set(POINT_DTYPE.names)


def test_decodes_big_endian_and_padded_rows():
    """cloud_to_array honours is_bigendian, point_step padding and row_step padding."""
    be = np.dtype({"names": ["x", "y", "z", "i"], "formats": [">f4", ">f4", ">f4", ">u2"],
                   "offsets": [0, 4, 8, 12], "itemsize": 16})
    pts = np.zeros(6, be)
    pts["x"] = np.arange(6)
    pts["i"] = np.arange(6) * 10
    rows = pts.reshape(2, 3)
    row_bytes = b"".join(r.tobytes() + b"\0" * 8 for r in rows)  # 8 bytes of row padding
    msg = PointCloud2(height=2, width=3, is_bigendian=True, point_step=16, row_step=56,
                      fields=[PointField(name="x", offset=0, datatype=PointField.FLOAT32, count=1),
                              PointField(name="y", offset=4, datatype=PointField.FLOAT32, count=1),
                              PointField(name="z", offset=8, datatype=PointField.FLOAT32, count=1),
                              PointField(name="i", offset=12, datatype=PointField.UINT16, count=1)])
    msg.data = row_bytes
    back = cloud_to_array(msg)
    assert back["x"].tolist() == list(range(6))
    assert back["i"].tolist() == [0, 10, 20, 30, 40, 50]


def test_array_to_cloud_marks_big_endian_input():
    pts = np.zeros(2, np.dtype([("x", ">f4"), ("y", ">f4"), ("z", ">f4")]))
    pts["y"] = [1.5, -2.0]
    msg = array_to_cloud(Header(), pts)
    assert msg.is_bigendian
    assert cloud_to_array(msg)["y"].tolist() == [1.5, -2.0]


def test_short_data_is_refused():
    msg = points_to_cloud(Header(), *_columns(4))
    msg.data = bytes(msg.data)[:-1]
    with pytest.raises(ValueError, match="too few"):
        cloud_to_array(msg)


def test_reuses_buffer():
    buf = np.empty(100, POINT_DTYPE)
    pos, frag, clu, strain = _columns(10)
    msg = points_to_cloud(Header(), pos, frag, clu, strain, out=buf)
    assert msg.width == 10
    np.testing.assert_array_equal(buf["x"][:10], pos[:, 0])


class _Event:
    def __init__(self, i):
        self.cluster, self.new_cluster, self.stretch = i, 100 + i, 0.1 * i
        self.location, self.normal = np.array([i, 2 * i, 3 * i], float), np.array([0.0, 0.0, 1.0])


def test_fracture_events_cloud():
    msg = fracture_events_to_cloud(Header(frame_id="w"), [_Event(1), _Event(2)])
    arr = cloud_to_array(msg)
    assert msg.width == 2 and msg.point_step == EVENT_DTYPE.itemsize
    assert arr["cluster"].tolist() == [1, 2] and arr["new_cluster"].tolist() == [101, 102]
    np.testing.assert_allclose(arr["y"], [2, 4])
    np.testing.assert_allclose(arr["nz"], [1, 1])
    np.testing.assert_allclose(arr["stretch"], [0.1, 0.2], rtol=1e-6)
    assert events_to_array([]).shape == (0,)


def test_packing_20k_points_is_fast():
    """No per-point Python: packing 20k points stays far below a per-point loop's cost."""
    import time
    cols = _columns(20000)
    buf = np.empty(20000, POINT_DTYPE)
    points_to_cloud(Header(), *cols, out=buf)
    t = time.perf_counter()
    for _ in range(10):
        points_to_cloud(Header(), *cols, out=buf)
    per_call = (time.perf_counter() - t) / 10
    assert per_call < 0.01, f"packing took {per_call * 1e3:.1f} ms"


@pytest.mark.skipif(sys.byteorder != "little", reason="host byte order")
def test_native_dtype_is_little_endian():
    pts = np.zeros(1, [("x", "f4"), ("y", "f4"), ("z", "f4")])
    assert not array_to_cloud(Header(), pts).is_bigendian
