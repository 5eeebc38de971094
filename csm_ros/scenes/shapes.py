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

#: Bounding box of the implicit heart (X^2 + 9/4 Y^2 + Z^2 - 1)^3 - X^2 Z^3 - 9/80 Y^2 Z^3 <= 0
#: (found numerically): |X| <= 1.13903, |Y| <= 0.67813, -1 <= Z <= 1.23665.
_HEART_X = 1.13903
_HEART_Y = 0.67813
_HEART_Z_LO = -1.0
_HEART_Z_HI = 1.23665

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
    """Heart from the implicit surface (X^2 + 9/4 Y^2 + Z^2 - 1)^3 - X^2 Z^3 - 9/80 Y^2 Z^3 <= 0.

    Oriented like the reference heart: lobes towards +y, tip towards -y, flat along z. The
    implicit X, Z (up), Y (depth) axes are stretched so the bounding box is ``scale * size``
    (x width, y height, z depth) [m], centred at the origin.
    """
    s = _vec3("size", size) * _positive("scale", scale)
    half = 0.5 * s
    kx = (2.0 * _HEART_X) / s[0]
    ky = (_HEART_Z_HI - _HEART_Z_LO) / s[1]
    kz = (2.0 * _HEART_Y) / s[2]
    z_mid = 0.5 * (_HEART_Z_HI + _HEART_Z_LO)

    def inside(p: np.ndarray) -> np.ndarray:
        X = p[:, 0] * kx
        Z = p[:, 1] * ky + z_mid
        Y = p[:, 2] * kz
        x2, y2, z3 = X * X, Y * Y, Z * Z * Z
        a = x2 + 2.25 * y2 + Z * Z - 1.0
        return a * a * a - x2 * z3 - (9.0 / 80.0) * y2 * z3 <= 0.0

    return Shape("heart", inside, tuple(-half), tuple(half))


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
