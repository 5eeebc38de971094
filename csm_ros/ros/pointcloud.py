"""PointCloud2 packing and unpacking with NumPy structured dtypes.

No per-point Python: a cloud is one structured array whose bytes become `msg.data` through
``.tobytes()`` (assigning a NumPy array to ``msg.data`` makes rclpy iterate over it: about a
thousand times slower for 20k points).

Layouts (little-endian, every field 4 bytes, height 1, dense):

- particles (`POINT_DTYPE`, 28 bytes): x, y, z FLOAT32 [m] at offsets 0/4/8, fragment INT32
  (connected piece) at 12, cluster INT32 (dominant cluster) at 16, strain FLOAT32 [1] at 20,
  rgb FLOAT32 at 24 (0x00RRGGBB bits, the PCL/RViz convention). ``output.points_fields``
  narrows it (`POINT_LAYOUTS`): ``xyz`` (12 bytes), ``xyz_fragment`` (16 bytes), ``all``.
- organized depth-camera clouds (`XYZ_DTYPE`, 12 bytes, height x width): x, y, z FLOAT32 [m]
  in the camera's optical frame, NaN for pixels that saw nothing (`is_dense` false).
- fracture events (`EVENT_DTYPE`, 36 bytes): x, y, z FLOAT32 [m] (location), nx, ny, nz
  FLOAT32 (unit crack-plane normal), cluster INT32 (the split cluster, -1 if culled),
  new_cluster INT32 (the appended half, -1 if culled), stretch FLOAT32 [1] (the largest
  principal stretch sigma_1 that triggered the split).
"""

from __future__ import annotations

import array
from typing import Iterable, Sequence

import numpy as np
from sensor_msgs.msg import PointCloud2, PointField
from std_msgs.msg import Header

from csm_ros.render import FRAGMENT_PALETTE  # noqa: F401 (re-exported)

#: PointField datatype -> NumPy type character.
_NUMPY_TYPE = {
    PointField.INT8: "i1",
    PointField.UINT8: "u1",
    PointField.INT16: "i2",
    PointField.UINT16: "u2",
    PointField.INT32: "i4",
    PointField.UINT32: "u4",
    PointField.FLOAT32: "f4",
    PointField.FLOAT64: "f8",
}
_DATATYPE = {(np.dtype(v).kind, np.dtype(v).itemsize): k for k, v in _NUMPY_TYPE.items()}


def _packed_dtype(fields: Sequence[tuple[str, str]]) -> np.dtype:
    return np.dtype([(name, "<" + t) for name, t in fields])


#: One published particle.
POINT_DTYPE = _packed_dtype([("x", "f4"), ("y", "f4"), ("z", "f4"), ("fragment", "i4"),
                             ("cluster", "i4"), ("strain", "f4"), ("rgb", "f4")])

#: x, y, z only (``output.points_fields: xyz`` and the organized depth cloud).
XYZ_DTYPE = _packed_dtype([("x", "f4"), ("y", "f4"), ("z", "f4")])

#: ``output.points_fields`` -> the packed layout of one point.
POINT_LAYOUTS = {
    "xyz": XYZ_DTYPE,
    "xyz_fragment": _packed_dtype([("x", "f4"), ("y", "f4"), ("z", "f4"), ("fragment", "i4")]),
    "all": POINT_DTYPE,
}

#: One fracture event.
EVENT_DTYPE = _packed_dtype([("x", "f4"), ("y", "f4"), ("z", "f4"), ("nx", "f4"), ("ny", "f4"),
                             ("nz", "f4"), ("cluster", "i4"), ("new_cluster", "i4"),
                             ("stretch", "f4")])


def point_fields(dtype: np.dtype) -> list[PointField]:
    """PointField list describing a flat structured `dtype` (scalar fields only)."""
    fields = []
    for name in dtype.names:
        sub, offset = dtype.fields[name][:2]
        key = (sub.kind, sub.itemsize)
        if key not in _DATATYPE or sub.shape:
            raise ValueError(f"field '{name}' of type {sub} has no PointField datatype")
        fields.append(PointField(name=name, offset=offset, datatype=_DATATYPE[key], count=1))
    return fields


def _byte_order(dtype: np.dtype) -> str:
    if dtype.byteorder == "=":
        return "<" if np.little_endian else ">"
    return dtype.byteorder


def array_to_cloud(header: Header, points: np.ndarray) -> PointCloud2:
    """A height-1 PointCloud2 holding the structured array `points` (one point per element)."""
    points = np.ascontiguousarray(points)
    orders = {_byte_order(points.dtype.fields[n][0]) for n in points.dtype.names} - {"|"}
    if len(orders) > 1:
        raise ValueError("fields of mixed byte order cannot form one PointCloud2")
    big = orders == {">"}
    msg = PointCloud2()
    msg.header = header
    msg.height = 1
    msg.width = int(points.shape[0])
    msg.fields = point_fields(points.dtype)
    msg.is_bigendian = bool(big)
    msg.point_step = int(points.dtype.itemsize)
    msg.row_step = msg.point_step * msg.width
    msg.is_dense = True
    msg.data = points.tobytes()
    return msg


_LAYOUT_FIELDS: dict = {}


def narrow_points(data, fields: str = "all") -> np.ndarray:
    """uint8 bytes of points packed in `POINT_DTYPE` (`data`: bytes-like, 28 per point) narrowed
    to the layout ``POINT_LAYOUTS[fields]`` (a copy per kept field; ``all`` returns `data`)."""
    if fields not in POINT_LAYOUTS:
        raise ValueError(f"unknown points_fields '{fields}' (use {', '.join(POINT_LAYOUTS)})")
    raw = np.frombuffer(memoryview(data).cast("B"), np.uint8)
    if fields == "all":
        return raw
    full = raw.view(POINT_DTYPE)
    layout = POINT_LAYOUTS[fields]
    out = np.empty(len(full), layout)
    for name in layout.names:
        out[name] = full[name]
    return out.view(np.uint8)


def packed_points_to_cloud(header: Header, data, count: int, fields: str = "all", *, width: int | None = None,
                           dense: bool = True, out: PointCloud2 | None = None) -> PointCloud2:
    """The `points` message from points already packed in the ``POINT_LAYOUTS[fields]`` layout
    (`data`: a bytes-like object of ``point_step * count`` bytes, e.g. `staging.CloudStaging.finish`
    through `narrow_points`): one copy of the bytes into the message, no per-field work (for
    ``all`` the same message as `points_to_cloud`). `width`: an organized cloud of
    ``count / width`` rows (default: one row); `dense`: no invalid (NaN) points.

    `out`: a message this function made before, filled again in place (its data buffer is
    reused, resized only when the size changes; for a publisher that serializes the message
    before it is filled again, as rclpy's ``publish`` does). Returns the message."""
    layout = POINT_LAYOUTS[fields]
    if fields not in _LAYOUT_FIELDS:
        _LAYOUT_FIELDS[fields] = point_fields(layout)
    step = layout.itemsize
    width = int(count) if width is None else int(width)
    if width <= 0 and count or (width and count % width):
        raise ValueError(f"{count} points do not make rows of {width}")
    with memoryview(data) as view:
        src = view.cast("B")
        if len(src) != count * step:
            raise ValueError(f"{len(src)} bytes for {count} points of {step} bytes")
        if out is None:
            buf = array.array("B")
            buf.frombytes(src)
            msg = PointCloud2()
            msg.data = buf
        else:
            msg, buf = out, out.data
            if len(buf) > len(src):
                del buf[len(src):]
            elif len(buf) < len(src):
                buf.frombytes(bytes(len(src) - len(buf)))
            with memoryview(buf) as dst:
                dst[:] = src
    msg.header = header
    msg.height = int(count) // width if width else 1
    msg.width = width
    msg.fields = list(_LAYOUT_FIELDS[fields])
    msg.is_bigendian = False
    msg.point_step = step
    msg.row_step = step * width
    msg.is_dense = bool(dense)
    return msg


def cloud_to_array(msg: PointCloud2) -> np.ndarray:
    """Decode any PointCloud2 into a flat structured array (one element per point).

    Honours field offsets, counts, `point_step`, `row_step` padding and `is_bigendian`.
    """
    order = ">" if msg.is_bigendian else "<"
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.datatype not in _NUMPY_TYPE:
            raise ValueError(f"field '{f.name}' has unknown datatype {f.datatype}")
        t = order + _NUMPY_TYPE[f.datatype]
        names.append(f.name)
        formats.append((t, (f.count,)) if f.count > 1 else t)
        offsets.append(f.offset)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets,
                      "itemsize": msg.point_step})
    count = msg.height * msg.width
    if count == 0:
        return np.empty(0, dtype)
    raw = np.frombuffer(msg.data, dtype=np.uint8)
    if len(raw) < msg.row_step * (msg.height - 1) + msg.point_step * msg.width:
        raise ValueError(f"cloud data has {len(raw)} bytes, too few for {msg.height}x{msg.width} points")
    if msg.row_step == msg.point_step * msg.width:
        return np.frombuffer(raw[:count * msg.point_step].tobytes(), dtype=dtype)
    rows = [raw[r * msg.row_step:r * msg.row_step + msg.width * msg.point_step] for r in range(msg.height)]
    return np.frombuffer(np.concatenate(rows).tobytes(), dtype=dtype)


def fragment_rgb(fragment: np.ndarray) -> np.ndarray:
    """Packed rgb (float32 carrying 0x00RRGGBB bits) of each fragment id."""
    fragment = np.asarray(fragment)
    idx = np.mod(fragment.astype(np.int64), len(FRAGMENT_PALETTE))
    return FRAGMENT_PALETTE[idx].view("<f4")


def unpack_rgb(rgb: np.ndarray) -> np.ndarray:
    """uint8 [N, 3] red, green, blue from a packed rgb float32 column."""
    bits = np.ascontiguousarray(rgb, dtype="<f4").view("<u4")
    return np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=-1).astype(np.uint8)


def pack_points(positions: np.ndarray, fragment: np.ndarray, cluster: np.ndarray,
                strain: np.ndarray, *, out: np.ndarray | None = None) -> np.ndarray:
    """Fill a `POINT_DTYPE` array from per-particle columns.

    Args:
        positions: float32 [N, 3] particle positions [m].
        fragment, cluster: int32 [N] fragment and dominant-cluster ids.
        strain: float32 [N] strain (damage indicator) [1].
        out: optional reusable buffer of at least N elements; a view of its first N is returned.
    """
    n = len(positions)
    if out is None or len(out) < n:
        out = np.empty(n, POINT_DTYPE)
    pts = out[:n]
    positions = np.asarray(positions)
    pts["x"] = positions[:, 0]
    pts["y"] = positions[:, 1]
    pts["z"] = positions[:, 2]
    pts["fragment"] = fragment
    pts["cluster"] = cluster
    pts["strain"] = strain
    pts["rgb"] = fragment_rgb(fragment)
    return pts


def points_to_cloud(header: Header, positions: np.ndarray, fragment: np.ndarray,
                    cluster: np.ndarray, strain: np.ndarray,
                    *, out: np.ndarray | None = None) -> PointCloud2:
    """The `points` message: every live particle with its fragment, cluster, strain and colour."""
    return array_to_cloud(header, pack_points(positions, fragment, cluster, strain, out=out))


def events_to_array(events: Iterable) -> np.ndarray:
    """`EVENT_DTYPE` array from fracture events (objects with cluster, new_cluster, location,
    normal, stretch); Python work is per event, never per particle."""
    events = list(events)
    arr = np.zeros(len(events), EVENT_DTYPE)
    if not events:
        return arr
    loc = np.array([np.asarray(e.location, dtype=np.float64).reshape(3) for e in events])
    nrm = np.array([np.asarray(e.normal, dtype=np.float64).reshape(3) for e in events])
    arr["x"], arr["y"], arr["z"] = loc.T
    arr["nx"], arr["ny"], arr["nz"] = nrm.T
    arr["cluster"] = [int(e.cluster) for e in events]
    arr["new_cluster"] = [int(e.new_cluster) for e in events]
    arr["stretch"] = [float(e.stretch) for e in events]
    return arr


def fracture_events_to_cloud(header: Header, events: Iterable) -> PointCloud2:
    """The `fracture_events` message: one point per fracture."""
    return array_to_cloud(header, events_to_array(events))
