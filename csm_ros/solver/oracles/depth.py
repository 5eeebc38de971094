"""NumPy float64 oracle of the virtual depth camera (`kernels/depth.py`): every pixel's ray
against every sphere, no bounding boxes, no keys."""

from __future__ import annotations

import numpy as np


def depth_image(positions: np.ndarray, radius, rotation: np.ndarray, position, fx: float, fy: float,
                cx: float, cy: float, width: int, height: int, near: float, far: float) -> np.ndarray:
    """float64 [height, width] depth [m] (optical z of the nearest sphere surface along each
    pixel's ray, NaN where none in [near, far]).

    Args:
        positions: [N, 3] sphere centres [m] (simulation frame); radius: scalar or [N] [m].
        rotation: [3, 3] world -> optical frame; position: [3] optical centre [m].
        fx, fy, cx, cy [px], width, height [px], near, far [m]: as `sensors.depth.CameraSpec`.
    Spheres that reach behind the camera (centre z <= radius) are left out, as in the kernel.
    """
    x = np.asarray(positions, np.float64).reshape(-1, 3)
    r = np.broadcast_to(np.asarray(radius, np.float64), (len(x),))
    c = (x - np.asarray(position, np.float64)) @ np.asarray(rotation, np.float64).T  # [N, 3] camera frame
    keep = c[:, 2] > r
    c, r = c[keep], r[keep]
    jj, ii = np.mgrid[0:height, 0:width]
    d = np.stack([(ii - cx) / fx, (jj - cy) / fy, np.ones_like(ii, dtype=np.float64)], axis=-1).reshape(-1, 3)
    best = np.full(len(d), np.inf)
    a = np.einsum("ij,ij->i", d, d)
    for start in range(0, len(c), 256):  # chunks of spheres: [pixels, chunk] at a time
        cc, rr = c[start:start + 256], r[start:start + 256]
        b = d @ cc.T
        disc = b * b - a[:, None] * (np.einsum("ij,ij->i", cc, cc) - rr * rr)[None, :]
        with np.errstate(invalid="ignore"):
            t = (b - np.sqrt(disc)) / a[:, None]
        t[(disc < 0) | (t < near) | (t > far)] = np.inf
        best = np.minimum(best, t.min(axis=1) if t.shape[1] else best)
    best[~np.isfinite(best)] = np.nan
    return best.reshape(height, width)


def sphere_depth_image(centre, sphere_radius: float, rotation: np.ndarray, position, fx: float, fy: float,
                       cx: float, cy: float, width: int, height: int) -> np.ndarray:
    """The analytic image of one sphere (centre [3] [m], radius [m]): float64 [height, width]
    depth [m], NaN off its silhouette (the same ray-sphere formula, one sphere)."""
    return depth_image(np.asarray(centre, np.float64).reshape(1, 3), sphere_radius, rotation, position, fx, fy,
                       cx, cy, width, height, 0.0, np.inf)
