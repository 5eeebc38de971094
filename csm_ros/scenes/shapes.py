"""Procedural solids as vectorised inside-tests with bounding boxes, plus a test-mesh writer.

Every shape is centred at the origin (its bounding box is symmetric about 0); scene loaders
translate the sampled particles afterwards. Lengths are in metres. A `Shape` is sampled with
`csm_ros.scenes.sampling.sample_volume(shape.inside, shape.bounds_min, shape.bounds_max, ...)`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np

#: The heart's outline is the 2D implicit heart (u^2 + v^2 - 1)^3 - K u^2 v^3 <= 0 (lobes towards
#: +v). K = 1 is the classic curve; K = 5/3 deepens the top notch to 0.140 of the height, as in
#: the reference heart-bn.txt sample. The outline is star-shaped about (0, _HEART_V_CENTRE) (every
#: ray from there crosses it once) and spans, found numerically, |u| <= 1.204271 (at v = 0.671)
#: and -1 <= v <= 1.326254 (at |u| = 0.616; the notch is at v = 1, the tip at v = -1).
_HEART_K = 5.0 / 3.0
_HEART_U = 1.204271
_HEART_V_LO = -1.0
_HEART_V_HI = 1.326254
_HEART_V_CENTRE = 0.2
#: Vertices of the polygon that approximates the outline for the rim (chord error < 0.1 mm at
#: the default size), and nodes of the in-plane distance grid along x.
_HEART_OUTLINE_VERTICES = 384
_HEART_GRID_NODES = 128
#: In-plane width of the rounded rim as a fraction of the outline's inradius (the largest distance
#: from inside to the outline): the depth is full (size z) deeper than this and falls off as a
#: quarter ellipse to 0 at the outline: at its widest (y = 0.2 m) the default heart is 0.14 m deep
#: 5 cm in from its side and 0.19 m at 10 cm (the reference: 0.12-0.15 and 0.17-0.19).
_HEART_RIM = 0.8

#: Default heart size [m] (x width, y height, z depth): the extent of the reference
#: ``heart-bn.txt`` sample (lobes up along +y, thin along z).
HEART_SIZE = (1.0, 0.9, 0.24)


@dataclass(frozen=True)
class Shape:
    """A solid: ``inside`` maps points float64 [m, 3] to bool [m]; the solid lies in the box
    ``bounds_min .. bounds_max`` (each a (3,) tuple) [m]."""

    name: str
    inside: Callable[[np.ndarray], np.ndarray]
    bounds_min: tuple[float, float, float]
    bounds_max: tuple[float, float, float]

    @property
    def size(self) -> tuple[float, float, float]:
        return tuple(float(h - l) for l, h in zip(self.bounds_min, self.bounds_max))


def _positive(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value) or value <= 0.0:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    return value


def _vec3(name: str, value) -> np.ndarray:
    v = np.asarray(value, dtype=np.float64).reshape(-1)
    if v.shape != (3,):
        raise ValueError(f"{name} must have 3 components, got {v.size}")
    for i, x in enumerate(v):
        _positive(f"{name}[{i}]", x)
    return v


def box(size) -> Shape:
    """Axis-aligned box of edge lengths `size` (x, y, z) [m]."""
    half = 0.5 * _vec3("size", size)

    def inside(p: np.ndarray) -> np.ndarray:
        return np.all(np.abs(p) <= half, axis=1)

    return Shape("box", inside, tuple(-half), tuple(half))


def bar(size) -> Shape:
    """A bar is a box (kept as a name for readability of scene files)."""
    return box(size)


def plate(size, thickness: float) -> Shape:
    """Thin box: `size` (x, y) in-plane edge lengths [m], `thickness` along z [m]."""
    s = np.asarray(size, dtype=np.float64).reshape(-1)
    if s.shape != (2,):
        raise ValueError(f"size must have 2 components (x, y), got {s.size}")
    return box((s[0], s[1], _positive("thickness", thickness)))


def sphere(radius: float) -> Shape:
    """Solid ball of `radius` [m]."""
    r = _positive("radius", radius)

    def inside(p: np.ndarray) -> np.ndarray:
        return np.einsum("ij,ij->i", p, p) <= r * r

    return Shape("sphere", inside, (-r,) * 3, (r,) * 3)


def shell(inner: float, outer: float) -> Shape:
    """Hollow ball between radii `inner` (>= 0) and `outer` [m]."""
    outer = _positive("outer", outer)
    inner = float(inner)
    if not math.isfinite(inner) or inner < 0.0 or inner >= outer:
        raise ValueError(f"inner must satisfy 0 <= inner < outer = {outer}, got {inner!r}")

    def inside(p: np.ndarray) -> np.ndarray:
        r2 = np.einsum("ij,ij->i", p, p)
        return (r2 <= outer * outer) & (r2 >= inner * inner)

    return Shape("shell", inside, (-outer,) * 3, (outer,) * 3)


def heart(size=HEART_SIZE, scale: float = 1.0) -> Shape:
    """Heart: the 2D outline (u^2 + v^2 - 1)^3 - 5/3 u^2 v^3 <= 0 extruded along z, with a rim
    rounded off as a quarter ellipse (see `_HEART_RIM`), like the reference heart-bn.txt sample.

    Lobes towards +y, tip towards -y, flat along z. The outline's u, v axes are stretched so the
    bounding box is ``scale * size`` (x width, y height, z depth) [m], centred at the origin.
    """
    s = _vec3("size", size) * _positive("scale", scale)
    half = 0.5 * s
    ku = (2.0 * _HEART_U) / s[0]
    kv = (_HEART_V_HI - _HEART_V_LO) / s[1]
    v_mid = 0.5 * (_HEART_V_HI + _HEART_V_LO)

    def outline(x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Implicit outline value at in-plane points [m]: <= 0 inside."""
        u, v = x * ku, y * kv + v_mid
        u2 = u * u
        a = u2 + v * v - 1.0
        return a * a * a - _HEART_K * u2 * v * v * v

    polygon = _star_outline(outline, (0.0, (_HEART_V_CENTRE - v_mid) / kv), 2.0 * float(np.hypot(*half[:2])),
                            _HEART_OUTLINE_VERTICES)
    depth = _signed_distance_grid(outline, polygon, half[:2], _HEART_GRID_NODES)
    rim = _HEART_RIM * depth.max_value

    def inside(p: np.ndarray) -> np.ndarray:
        t = np.clip(depth(p[:, 0], p[:, 1]) / rim, 0.0, 1.0)
        return (outline(p[:, 0], p[:, 1]) <= 0.0) & (np.abs(p[:, 2]) <= half[2] * np.sqrt(t * (2.0 - t)))

    return Shape("heart", inside, tuple(-half), tuple(half))


def _star_outline(outline: Callable[[np.ndarray, np.ndarray], np.ndarray], centre, radius: float,
                  vertices: int) -> np.ndarray:
    """Polygon [vertices, 2] [m] on the curve ``outline == 0``, by bisection along rays from
    `centre` [m]; the region ``outline <= 0`` must be star-shaped about it and lie within
    `radius` [m] of it."""
    angle = np.linspace(0.0, 2.0 * np.pi, vertices, endpoint=False)
    direction = np.stack([np.sin(angle), np.cos(angle)], axis=1)
    reach = np.zeros(len(angle))
    beyond = np.full(len(angle), radius)
    for _ in range(60):
        r = 0.5 * (reach + beyond)
        ok = outline(centre[0] + r * direction[:, 0], centre[1] + r * direction[:, 1]) <= 0.0
        reach, beyond = np.where(ok, r, reach), np.where(ok, beyond, r)
    return np.asarray(centre) + reach[:, None] * direction


class _GridFunction:
    """Bilinear interpolation of `values` [nx, ny] given at nodes spaced `step` (2,) [m] from `low`."""

    def __init__(self, values: np.ndarray, low: np.ndarray, step: np.ndarray):
        self.values, self.low, self.step = values, low, step
        self.max_value = float(values.max())

    def __call__(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        n = np.array(self.values.shape) - 1
        fx = np.clip((x - self.low[0]) / self.step[0], 0.0, n[0])
        fy = np.clip((y - self.low[1]) / self.step[1], 0.0, n[1])
        i, j = np.minimum(fx.astype(np.int64), n[0] - 1), np.minimum(fy.astype(np.int64), n[1] - 1)
        a, b = fx - i, fy - j
        f = self.values
        return ((1 - a) * ((1 - b) * f[i, j] + b * f[i, j + 1])
                + a * ((1 - b) * f[i + 1, j] + b * f[i + 1, j + 1]))


def _signed_distance_grid(outline, polygon: np.ndarray, half: np.ndarray, nodes: int) -> _GridFunction:
    """In-plane distance [m] to the closed `polygon` [k, 2] (positive where ``outline <= 0``) on a
    grid over ``-half .. half`` with `nodes` intervals along x (and as many per metre along y)."""
    counts = (nodes, max(2, round(nodes * half[1] / half[0])))
    axes = [np.linspace(-h, h, c + 1) for h, c in zip(half, counts)]
    gx, gy = np.meshgrid(*axes, indexing="ij")
    points = np.stack([gx.ravel(), gy.ravel()], axis=1)
    edge = np.roll(polygon, -1, axis=0) - polygon
    edge_len2 = np.einsum("ij,ij->i", edge, edge)
    dist = np.empty(len(points))
    for start in range(0, len(points), 1024):
        d = points[start:start + 1024, None, :] - polygon[None]
        t = np.clip(np.einsum("pkj,kj->pk", d, edge) / edge_len2, 0.0, 1.0)
        d -= t[..., None] * edge
        dist[start:start + 1024] = np.sqrt(np.einsum("pkj,pkj->pk", d, d).min(axis=1))
    dist = np.where(outline(points[:, 0], points[:, 1]) <= 0.0, dist, -dist).reshape(gx.shape)
    return _GridFunction(dist, -half, np.array([ax[1] - ax[0] for ax in axes]))


#: Shape constructors by the ``type`` name used in scene files.
SHAPES: dict[str, Callable[..., Shape]] = {
    "box": box,
    "bar": bar,
    "plate": plate,
    "sphere": sphere,
    "shell": shell,
    "heart": heart,
}


def write_test_mesh(path, kind: str = "icosphere", size: float = 1.0) -> Path:
    """Write a small watertight mesh for tests; the format follows the suffix (.obj .stl .ply .glb).

    Args:
        path: output file.
        kind: ``icosphere`` (radius ``size/2``), ``box`` (edge ``size``) or ``open`` (a box with
            one face removed: not watertight, for error tests).
        size: overall size [m].

    Returns:
        The path written.
    """
    import trimesh

    if kind == "icosphere":
        mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.5 * size)
    elif kind == "box":
        mesh = trimesh.creation.box(extents=(size, size, size))
    elif kind == "open":
        mesh = trimesh.creation.box(extents=(size, size, size))
        mesh = trimesh.Trimesh(mesh.vertices, mesh.faces[2:], process=False)
    else:
        raise ValueError(f"unknown test mesh kind {kind!r}")
    path = Path(path)
    mesh.export(path)
    return path
