"""Messages of the stream -> NumPy arrays for the view (vectorised; no per-point Python).

Each function raises `ValueError` with a reason for a message it cannot show (a missing
field, data too short for its declared size); the viewer logs the reason and keeps running.
"""

from __future__ import annotations

import numpy as np

from csm_ros.ros.pointcloud import cloud_to_array
from csm_ros.view.colors import point_colors

XYZ = ("x", "y", "z")


def cloud_xyz(points: np.ndarray) -> np.ndarray:
    """float32 [N, 3] positions [m] of a decoded cloud; raises ValueError without x, y, z."""
    names = points.dtype.names or ()
    missing = [n for n in XYZ if n not in names]
    if missing:
        raise ValueError(f"cloud has no field {', '.join(missing)} (fields: {', '.join(names) or 'none'})")
    for n in XYZ:
        if points.dtype[n].shape != ():
            raise ValueError(f"field {n} has count {points.dtype[n].shape[0]}; x, y and z must be scalars")
    return np.stack([points[n] for n in XYZ], axis=-1).astype(np.float32, copy=False)


def points_for_view(msg) -> tuple[np.ndarray, np.ndarray]:
    """Positions float32 [N, 3] [m] and colours uint8 [N, 3] of a `points` PointCloud2.

    Points with a non-finite coordinate are left out (they cannot be drawn).
    """
    points = cloud_to_array(msg)
    xyz = cloud_xyz(points)
    colors = point_colors(points)
    finite = np.isfinite(xyz).all(axis=1)
    if not finite.all():
        xyz, colors = xyz[finite], colors[finite]
    return np.ascontiguousarray(xyz), np.ascontiguousarray(colors)


def fracture_locations(msg) -> np.ndarray:
    """float32 [M, 3] locations [m] of a `fracture_events` PointCloud2 (finite ones)."""
    xyz = cloud_xyz(cloud_to_array(msg))
    return np.ascontiguousarray(xyz[np.isfinite(xyz).all(axis=1)])
