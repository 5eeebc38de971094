"""Point colours of the viewer: uint8 RGB, vectorised (no per-point Python).

Clouds are coloured by their `fragment` field with the node's palette
(`csm_ros.render.FRAGMENT_PALETTE`, the colours of the cloud's own `rgb` field), so the view
matches RViz's RGB8 colouring. Fracture locations get `FRACTURE_RGB`, a colour outside the
palette.
"""

from __future__ import annotations

import numpy as np

from csm_ros.ros.pointcloud import fragment_rgb, unpack_rgb

#: Fracture locations (magenta: not a palette colour).
FRACTURE_RGB = (255, 0, 255)
#: Points of a cloud without a `fragment` or `rgb` field.
FALLBACK_RGB = (160, 160, 160)


def fragment_colors(fragment: np.ndarray) -> np.ndarray:
    """uint8 [N, 3] palette colour of each fragment id (int [N]; any integer, ids wrap)."""
    return unpack_rgb(fragment_rgb(np.asarray(fragment)))


def point_colors(points: np.ndarray) -> np.ndarray:
    """uint8 [N, 3] colours of a decoded cloud (structured array, `cloud_to_array`): by
    a scalar `fragment` field when present, else a scalar 4-byte packed `rgb` field, else
    `FALLBACK_RGB`."""
    names = points.dtype.names or ()
    if "fragment" in names and points.dtype["fragment"].shape == ():
        return fragment_colors(points["fragment"])
    if "rgb" in names and points.dtype["rgb"].shape == () and points.dtype["rgb"].itemsize == 4:
        return unpack_rgb(points["rgb"])
    return np.tile(np.asarray(FALLBACK_RGB, np.uint8), (len(points), 1))
