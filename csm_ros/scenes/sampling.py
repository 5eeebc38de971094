"""Fill a volume with evenly spaced, blue-noise-like particles.

Method (vectorised NumPy, deterministic for a seed):

1. *Stratified lattice*: the bounding box is covered by cubic cells of edge ``spacing`` (the
   lattice is centred on the box); every cell gets one point uniformly at random inside it.
   Points for which ``inside(points)`` is false are dropped, so the number density is exactly
   ``1 / spacing**3`` in expectation and the particle count is ``volume / spacing**3``.
2. *Relaxation*: a few Jacobi sweeps push apart lattice neighbours closer than
   ``RELAX_RADIUS * spacing``; each point stays inside its own cell (so the stratification, and
   with it the density, is kept) and moves that would leave the volume are shortened or undone.
   The few pairs still closer than ``MIN_DISTANCE * spacing`` (pinned against the surface) lose
   one member, so the minimum distance is guaranteed >= 0.5 ``spacing`` (typically 0.55-0.7) and
   the median nearest-neighbour distance is ~0.88 ``spacing``.
3. With a target ``count`` instead of a ``spacing``, the spacing is solved for (a few cheap
   passes of step 1) and the surplus of at most a few per mille is removed, most crowded first,
   so the result has exactly ``count`` particles.

Units: whatever the inside-test uses (scenes use metres). Shapes: points are float64 [n, 3].
"""

from __future__ import annotations

from typing import Callable

import numpy as np

InsideTest = Callable[[np.ndarray], np.ndarray]
"""points float64 [m, 3] -> bool [m]: True where the point is inside the volume."""

#: Pairs closer than this multiple of the spacing are pushed apart by the relaxation.
RELAX_RADIUS = 0.9
#: Default number of relaxation sweeps.
RELAX_ITERATIONS = 6
#: After relaxation, one point of every pair still closer than this multiple of the spacing
#: (a few pairs pinned against the surface) is removed.
MIN_DISTANCE = 0.5
#: Refuse lattices with more cells than this (a spacing far too small for the volume).
MAX_CELLS = 4_000_000



class TooManyParticles(ValueError):
    """A sample would hold more particles than its `max_count`."""


# Half of the 26-neighbourhood (each unordered pair of cells once).
_HALF_STENCIL = np.array(
    [(i, j, k) for i in (-1, 0, 1) for j in (-1, 0, 1) for k in (-1, 0, 1) if (i, j, k) > (0, 0, 0)],
    dtype=np.int64,
)


def sample_volume(
    inside: InsideTest,
    bounds_min,
    bounds_max,
    *,
    spacing: float | None = None,
    count: int | None = None,
    seed: int = 0,
    relax_iterations: int = RELAX_ITERATIONS,
    max_count: int | None = None,
) -> np.ndarray:
    """Sample the volume ``{x in box : inside(x)}`` with evenly spaced particles.

    Args:
        inside: vectorised inside-test, points float64 [m, 3] -> bool [m].
        bounds_min, bounds_max: (3,) corners of a box containing the volume.
        spacing: mean particle spacing (number density ``1/spacing**3``); give this or `count`.
        count: exact number of particles wanted; give this or `spacing`.
        seed: random seed; equal inputs and seed give identical output.
        relax_iterations: relaxation sweeps (0: plain stratified jitter, no minimum distance).
        max_count: refuse (ValueError, before the relaxation, which is the slow part) a sample
            of more particles than this.

    Returns:
        float64 [n, 3] positions.

    Raises:
        ValueError: bad arguments, a spacing too small for the box, an empty volume, or more
            than `max_count` particles.
    """
    lo, hi = _check_bounds(bounds_min, bounds_max)
    if (spacing is None) == (count is None):
        raise ValueError("give exactly one of spacing or count")
    if spacing is not None:
        spacing = float(spacing)
        if not np.isfinite(spacing) or spacing <= 0.0:
            raise ValueError(f"spacing must be a finite number > 0, got {spacing!r}")
        return _relaxed_sample(inside, lo, hi, spacing, seed, relax_iterations, max_count)

    if isinstance(count, bool) or int(count) != count or count < 1:
        raise ValueError(f"count must be a positive integer, got {count!r}")
    count = int(count)
    if max_count is not None and count > max_count:
        raise TooManyParticles(f"{count} particles asked for, more than the {max_count} allowed")
    spacing = solve_spacing(inside, lo, hi, count, seed)
    for _ in range(8):
        points = _relaxed_sample(inside, lo, hi, spacing, seed, relax_iterations)
        if len(points) >= count:
            return _drop_most_crowded(points, len(points) - count, spacing)
        spacing *= 0.999 * float(np.cbrt(len(points) / count))
    raise ValueError(f"could not place {count} particles in the volume")


def solve_spacing(inside: InsideTest, lo: np.ndarray, hi: np.ndarray, count: int, seed: int) -> float:
    """Largest tried spacing whose stratified sample has at least `count` and at most
    ``count * (1 + 0.004)`` (+2) points inside."""
    extent = hi - lo
    spacing = float(np.cbrt(np.prod(extent) / count))
    tolerance = max(2, int(0.004 * count))
    best = None
    for _ in range(20):
        n = len(_stratified(inside, lo, hi, spacing, seed)[0])
        if n >= count and (best is None or spacing > best):
            best = spacing
        if count <= n <= count + tolerance:
            return spacing
        if n == 0:
            spacing *= 0.7
        else:  # aim slightly high so a later pass lands at or above the count
            spacing *= float(np.clip(np.cbrt(n / count), 0.5, 2.0)) * (1.0 if n >= count else 0.999)
    if best is None:
        raise ValueError(f"could not place {count} particles in the volume")
    return best


def _check_bounds(bounds_min, bounds_max) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(bounds_min, dtype=np.float64).reshape(3)
    hi = np.asarray(bounds_max, dtype=np.float64).reshape(3)
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(hi > lo)):
        raise ValueError(f"bad bounding box {lo.tolist()} .. {hi.tolist()}")
    return lo, hi


def _lattice(lo: np.ndarray, hi: np.ndarray, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell counts int64 (3,) and lattice origin (3,) of a lattice of cells centred on the box."""
    dims = np.maximum(np.ceil((hi - lo) / spacing - 1e-9), 1).astype(np.int64)
    if np.prod(dims.astype(np.float64)) > MAX_CELLS:
        raise ValueError(
            f"spacing {spacing:g} is too small for a box of size {(hi - lo).tolist()} "
            f"({int(np.prod(dims.astype(np.float64)))} cells > {MAX_CELLS})"
        )
    origin = 0.5 * (lo + hi) - 0.5 * dims * spacing
    return dims, origin


def _stratified(inside: InsideTest, lo, hi, spacing: float, seed: int):
    """One uniformly jittered point per cell, kept where inside and within the box.

    Returns (points float64 [n,3], cells int64 [n,3], dims int64 (3,), origin (3,)).
    """
    dims, origin = _lattice(lo, hi, spacing)
    rng = np.random.default_rng(seed)
    cells = np.indices(dims).reshape(3, -1).T
    points = origin + (cells + rng.random(cells.shape)) * spacing
    keep = np.all((points >= lo) & (points <= hi), axis=1)
    keep[keep] = np.asarray(inside(points[keep]), dtype=bool)
    return points[keep], cells[keep], dims, origin


def _relaxed_sample(inside, lo, hi, spacing, seed, iterations, max_count=None) -> np.ndarray:
    points, cells, dims, origin = _stratified(inside, lo, hi, spacing, seed)
    if len(points) == 0:
        raise ValueError(f"no particle fits in the volume at spacing {spacing:g}")
    if max_count is not None and len(points) > max_count:
        raise TooManyParticles(f"spacing {spacing:g} gives {len(points)} particles, more than the {max_count} allowed")
    if iterations > 0 and len(points) > 1:
        points = _relax(inside, points, cells, dims, origin, spacing, iterations)
        points = _drop_too_close(points, MIN_DISTANCE * spacing)
    return points


def _neighbour_pairs(cells: np.ndarray, dims: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pairs (a, b) of points in neighbouring cells, and per point its neighbour count."""
    grid = np.full(tuple(dims + 2), -1, dtype=np.int64)  # padded by one cell on each side
    c = cells + 1
    grid[c[:, 0], c[:, 1], c[:, 2]] = np.arange(len(cells))
    a_list, b_list = [], []
    for off in _HALF_STENCIL:
        n = c + off
        other = grid[n[:, 0], n[:, 1], n[:, 2]]
        has = other >= 0
        a_list.append(np.nonzero(has)[0])
        b_list.append(other[has])
    a = np.concatenate(a_list)
    b = np.concatenate(b_list)
    degree = np.bincount(a, minlength=len(cells)) + np.bincount(b, minlength=len(cells))
    return a, b, degree


def _relax(inside, points, cells, dims, origin, spacing, iterations) -> np.ndarray:
    a, b, degree = _neighbour_pairs(cells, dims)
    boundary = degree < 26  # only these can leave the volume by moving inside their own cell
    cell_lo = origin + cells * spacing + 1e-6 * spacing
    cell_hi = cell_lo + (1.0 - 2e-6) * spacing
    radius = RELAX_RADIUS * spacing
    n = len(points)
    x = points.copy()
    for _ in range(iterations):
        d = x[a] - x[b]
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        close = dist < radius
        if not np.any(close):
            break
        ia, ib, dc, rc = a[close], b[close], d[close], dist[close]
        # Each point of a too-close pair moves half the overlap away from the other.
        push = (0.5 * (radius - rc) / np.maximum(rc, 1e-12 * spacing))[:, None] * dc
        disp = np.zeros_like(x)
        for axis in range(3):
            disp[:, axis] = np.bincount(ia, push[:, axis], n) - np.bincount(ib, push[:, axis], n)
        # Jacobi step, damped so crowded points do not overshoot.
        count = np.bincount(ia, minlength=n) + np.bincount(ib, minlength=n)
        disp /= np.maximum(count, 1)[:, None] ** 0.5
        proposal = np.clip(x + disp, cell_lo, cell_hi)
        rows = np.nonzero(boundary & np.any(proposal != x, axis=1))[0]
        # A boundary point whose move leaves the volume tries half and a quarter of the move,
        # then stays where it was.
        for fraction in (1.0, 0.5, 0.25):
            if len(rows) == 0:
                break
            trial = x[rows] + fraction * (proposal[rows] - x[rows])
            ok = np.asarray(inside(trial), dtype=bool)
            proposal[rows[ok]] = trial[ok]
            rows = rows[~ok]
        proposal[rows] = x[rows]
        x = proposal
    return x


def _drop_too_close(points: np.ndarray, min_distance: float) -> np.ndarray:
    """Greedily remove points until no two are closer than `min_distance` (lowest index kept)."""
    keep = np.ones(len(points), dtype=bool)
    while True:
        idx = np.nonzero(keep)[0]
        nn, partner = _nearest(points[idx], min_distance)
        close = nn < min_distance
        if not np.any(close):
            return points[keep]
        # Of each close pair drop the member with the larger index (the other one survives).
        drop = idx[close & (partner < np.arange(len(idx)))]
        if len(drop) == 0:  # cannot happen for distinct pairs, guard against an endless loop
            drop = idx[close][:1]
        keep[drop] = False


def _drop_most_crowded(points: np.ndarray, surplus: int, spacing: float) -> np.ndarray:
    """Remove `surplus` points, each time the one with the smallest nearest-neighbour distance."""
    if surplus <= 0:
        return points
    nn = nearest_neighbor_distances(points, spacing)
    order = np.argsort(nn, kind="stable")
    keep = np.ones(len(points), dtype=bool)
    keep[order[:surplus]] = False
    return points[keep]


def nearest_neighbor_distances(points: np.ndarray, max_distance: float) -> np.ndarray:
    """Distance from each point to its nearest other point, capped at `max_distance`.

    Args:
        points: float64 [n, 3].
        max_distance: search radius (> 0); points with no neighbour within it get this value.
            Keep it a small multiple of the spacing: the cost grows with its cube.

    Returns:
        float64 [n].
    """
    return _nearest(np.asarray(points, dtype=np.float64), float(max_distance))[0]


def _nearest(p: np.ndarray, max_distance: float) -> tuple[np.ndarray, np.ndarray]:
    """Nearest-neighbour distance float64 [n] (capped) and index int64 [n] (-1: none in range),
    by a uniform grid of cell size `max_distance`."""
    n = len(p)
    dist_out = np.full(n, max_distance)
    partner = np.full(n, -1, dtype=np.int64)
    if n < 2:
        return dist_out, partner
    cell = np.floor((p - p.min(axis=0)) / max_distance).astype(np.int64)
    dims = cell.max(axis=0) + 3
    key = ((cell[:, 0] + 1) * dims[1] + (cell[:, 1] + 1)) * dims[2] + (cell[:, 2] + 1)
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    for off in np.indices((3, 3, 3)).reshape(3, -1).T - 1:
        nkey = key + (off[0] * dims[1] + off[1]) * dims[2] + off[2]
        start = np.searchsorted(sorted_key, nkey, side="left")
        length = np.searchsorted(sorted_key, nkey, side="right") - start
        total = int(length.sum())
        if total == 0:
            continue
        src = np.repeat(np.arange(n), length)
        first = np.repeat(start - np.cumsum(length) + length, length)
        dst = order[first + np.arange(total)]
        valid = src != dst
        src, dst = src[valid], dst[valid]
        d = p[src] - p[dst]
        dist = np.sqrt(np.einsum("ij,ij->i", d, d))
        # Per source the closest candidate of this offset, then merge with the best so far.
        best = np.lexsort((dist, src))
        src, dst, dist = src[best], dst[best], dist[best]
        head = np.ones(len(src), dtype=bool)
        head[1:] = src[1:] != src[:-1]
        src, dst, dist = src[head], dst[head], dist[head]
        better = dist < dist_out[src]
        dist_out[src[better]] = dist[better]
        partner[src[better]] = dst[better]
    return dist_out, partner


def load_mesh(path_or_mesh):
    """A `trimesh.Trimesh` from a file trimesh reads (OBJ, STL, PLY, GLB/GLTF, OFF, ...) or a mesh.

    Multi-part files (scenes) are concatenated. Raises ValueError when the file cannot be read,
    holds no triangles, or the mesh is not watertight.
    """
    import trimesh

    if isinstance(path_or_mesh, trimesh.Trimesh):
        mesh = path_or_mesh
    else:
        try:
            mesh = trimesh.load(str(path_or_mesh), force="mesh")
        except Exception as exc:  # trimesh raises many types for unreadable files
            raise ValueError(f"cannot read mesh: {type(exc).__name__}: {exc}") from None
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("the file holds no triangles")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError("mesh vertices contain NaN or Inf")
    if not mesh.is_watertight:
        raise ValueError(
            f"mesh is not watertight ({len(mesh.faces)} faces); the inside of an open surface "
            "is undefined, close it first (e.g. trimesh.repair.fill_holes)"
        )
    return mesh


def sample_mesh(
    path_or_mesh,
    *,
    spacing: float | None = None,
    count: int | None = None,
    seed: int = 0,
    relax_iterations: int = RELAX_ITERATIONS,
    max_count: int | None = None,
) -> np.ndarray:
    """Sample the solid bounded by a closed mesh (see `sample_volume`; units of the mesh file).

    Args:
        path_or_mesh: mesh file path or a `trimesh.Trimesh`; must be watertight.
        spacing, count, seed, relax_iterations, max_count: as for `sample_volume`.

    Returns:
        float64 [n, 3] positions in the mesh's coordinates.
    """
    from .mesh_inside import MeshInsideTest

    mesh = load_mesh(path_or_mesh)
    inside = MeshInsideTest(mesh.vertices, mesh.faces)
    lo, hi = mesh.bounds
    pad = 1e-9 * float(np.max(hi - lo))
    return sample_volume(
        inside, lo - pad, hi + pad, spacing=spacing, count=count, seed=seed,
        relax_iterations=relax_iterations, max_count=max_count,
    )
