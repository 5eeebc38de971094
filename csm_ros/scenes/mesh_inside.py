"""Vectorised point-in-mesh test for closed triangle meshes (NumPy only).

`trimesh.Trimesh.contains` needs the optional ``rtree`` or ``embree`` packages; this module does
the same job without them: rays from each query point along three fixed orthogonal, generic
directions (a rotated x, y, z, so rays from points on a mesh's symmetry planes do not run
exactly through its edges and vertices) are intersected with
the triangles (binned on a 2-D grid perpendicular to the ray so each point only tests the few
triangles above it), the crossing parity of each ray says inside/outside, and the majority of
the three rays decides (so a ray that grazes an edge or vertex cannot flip the answer).
Orientation of the faces does not matter; the mesh must be closed (watertight).
"""

from __future__ import annotations

import numpy as np

#: Upper bound on (point, triangle) candidate pairs processed at once (memory ~ 200 B each).
PAIR_CHUNK = 2_000_000


class _AxisBins:
    """Triangles binned on a grid in the plane perpendicular to one axis."""

    def __init__(self, triangles: np.ndarray, axis: int):
        self.axis = axis
        self.uv_axes = [a for a in range(3) if a != axis]
        uv = triangles[:, :, self.uv_axes]  # [F, 3 vertices, 2]
        p0, p1, p2 = uv[:, 0], uv[:, 1], uv[:, 2]
        area = _cross2(p1 - p0, p2 - p0)  # twice the signed projected area
        scale = np.abs(uv).max() if uv.size else 1.0
        keep = np.abs(area) > 1e-14 * max(scale, 1e-300) ** 2  # parallel to the ray: never hit
        self.p = uv[keep]
        self.h = triangles[keep][:, :, axis]
        self.area = area[keep]

        self.lo = uv.reshape(-1, 2).min(axis=0)
        hi = uv.reshape(-1, 2).max(axis=0)
        n_tri = max(len(self.p), 1)
        self.grid = int(np.clip(2.0 * np.sqrt(n_tri), 1, 1024))
        self.cell = np.maximum((hi - self.lo) / self.grid, 1e-300)

        tri_lo = self._cell_of(self.p.min(axis=1))
        tri_hi = self._cell_of(self.p.max(axis=1))
        span = tri_hi - tri_lo + 1  # [F', 2]
        per_tri = span[:, 0] * span[:, 1]
        tri = np.repeat(np.arange(len(self.p)), per_tri)
        local = np.arange(len(tri)) - np.repeat(np.cumsum(per_tri) - per_tri, per_tri)
        cu = tri_lo[tri, 0] + local // span[tri, 1]
        cv = tri_lo[tri, 1] + local % span[tri, 1]
        cell_id = cu * self.grid + cv
        order = np.argsort(cell_id, kind="stable")
        self.cell_tris = tri[order]
        self.cell_start = np.searchsorted(cell_id[order], np.arange(self.grid * self.grid + 1))

    def _cell_of(self, uv: np.ndarray) -> np.ndarray:
        c = np.floor((uv - self.lo) / self.cell).astype(np.int64)
        return np.clip(c, 0, self.grid - 1)

    def crossings_odd(self, points: np.ndarray) -> np.ndarray:
        """bool [m]: the ray from each point along +axis crosses the surface an odd number of times."""
        q = points[:, self.uv_axes]
        h = points[:, self.axis]
        c = self._cell_of(q)
        cid = c[:, 0] * self.grid + c[:, 1]
        start = self.cell_start[cid]
        length = self.cell_start[cid + 1] - start
        hits = np.zeros(len(points), dtype=np.int64)
        # Chunk the points so the candidate pairs stay bounded.
        cum = np.cumsum(length)
        begin, m = 0, len(points)
        while begin < m:
            base = cum[begin - 1] if begin else 0
            end = int(np.searchsorted(cum, base + PAIR_CHUNK, side="right"))
            end = min(max(end, begin + 1), m)
            self._count(q, h, start, length, begin, end, hits)
            begin = end
        return (hits % 2) == 1

    def _count(self, q, h, start, length, begin, end, hits) -> None:
        ln = length[begin:end]
        total = int(ln.sum())
        if total == 0:
            return
        pt = np.repeat(np.arange(begin, end), ln)
        first = np.repeat(start[begin:end] - np.cumsum(ln) + ln, ln)
        tri = self.cell_tris[first + np.arange(total)]
        p = self.p[tri]
        x = q[pt]
        area = self.area[tri]
        # Barycentric coordinates times the signed area; inside when all share its sign.
        l0 = _cross2(p[:, 2] - p[:, 1], x - p[:, 1]) / area
        l1 = _cross2(p[:, 0] - p[:, 2], x - p[:, 2]) / area
        l2 = 1.0 - l0 - l1
        inside = (l0 > 0.0) & (l1 > 0.0) & (l2 > 0.0)
        hh = self.h[tri]
        height = l0 * hh[:, 0] + l1 * hh[:, 1] + l2 * hh[:, 2]
        crossing = inside & (height > h[pt])
        hits += np.bincount(pt[crossing], minlength=len(hits))


def _ray_frame() -> np.ndarray:
    """A fixed rotation (columns: the three ray directions), far from any axis or diagonal."""
    a, b, c = 0.3713, 0.6180, 0.2071  # rotation angles [rad] about x, then y, then z
    rx = np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])
    ry = np.array([[np.cos(b), 0, np.sin(b)], [0, 1, 0], [-np.sin(b), 0, np.cos(b)]])
    rz = np.array([[np.cos(c), -np.sin(c), 0], [np.sin(c), np.cos(c), 0], [0, 0, 1]])
    return rz @ ry @ rx


_RAY_FRAME = _ray_frame()


def _cross2(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


class MeshInsideTest:
    """Callable inside-test of a closed mesh: points float64 [m, 3] -> bool [m].

    Args:
        vertices: float64 [V, 3]; faces: int [F, 3] triangle vertex indices.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray):
        triangles = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
        self.bounds_min = triangles.reshape(-1, 3).min(axis=0)
        self.bounds_max = triangles.reshape(-1, 3).max(axis=0)
        self._center = 0.5 * (self.bounds_min + self.bounds_max)
        rotated = (triangles - self._center) @ _RAY_FRAME
        self._bins = [_AxisBins(rotated, axis) for axis in range(3)]

    def __call__(self, points: np.ndarray) -> np.ndarray:
        pts = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        result = np.zeros(len(pts), dtype=bool)
        in_box = np.all((pts >= self.bounds_min) & (pts <= self.bounds_max), axis=1)
        sub = pts[in_box]
        if len(sub):
            sub = (sub - self._center) @ _RAY_FRAME
            votes = sum(b.crossings_odd(sub).astype(np.int64) for b in self._bins)
            result[in_box] = votes >= 2
        return result
