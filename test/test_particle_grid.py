"""The contact grid (`ParticleGridBuilder`): every particle sits in its own cell in id order, and
a query over the cells around a point finds exactly the particles a brute-force search finds,
also for scenes wider than the wrapped grid and after rebuilds with other counts."""

import numpy as np
import pytest
import warp as wp

from csm_ros.solver.kernels.particle_grid import ParticleGrid, cell_index, cell_of, wrap
from csm_ros.solver.particle_grid import GRID_DIMS, ParticleGridBuilder, grid_dim

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


@wp.kernel
def neighbours_within(grid: ParticleGrid, x: wp.array(dtype=wp.vec3), radius: float, max_out: int,
                      found: wp.array2d(dtype=int), found_count: wp.array(dtype=int)):
    i = wp.tid()
    xi = x[i]
    lo = cell_of(grid, xi - wp.vec3(radius))
    hi = cell_of(grid, xi + wp.vec3(radius))
    n = int(0)
    for cx in range(lo[0], hi[0] + 1):
        wx = wrap(grid, cx)
        for cy in range(lo[1], hi[1] + 1):
            wy = wrap(grid, cy)
            for cz in range(lo[2], hi[2] + 1):
                key = cell_index(grid, wx, wy, wrap(grid, cz))
                k = grid.start[key]
                end = k + grid.count[key]
                while k < end:  # (a while loop: cheaper than range() with run-time bounds)
                    j = grid.particles[k]
                    k += 1
                    if j != i and wp.length(x[j] - xi) < radius:
                        if n < max_out:
                            found[i, n] = j
                        n += 1
    found_count[i] = n


def brute_force(x, radius):
    d = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=2)
    np.fill_diagonal(d, np.inf)
    return [set(np.flatnonzero(row < radius)) for row in d]


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("extent", [0.5, 8.0])  # inside the grid / wrapping around it many times
def test_grid_query_finds_what_brute_force_finds(device, extent):
    rng = np.random.default_rng(3)
    capacity, width = 3000, 0.1
    builder = ParticleGridBuilder(capacity, device)
    for n in (2500, 1200):  # a rebuild with fewer particles leaves nothing stale
        x = rng.uniform(-extent / 2, extent / 2, size=(n, 3)).astype(np.float32)
        x[: n // 10] = x[n // 10: 2 * (n // 10)] + rng.normal(0, 0.01, size=(n // 10, 3))  # close pairs
        xs = wp.zeros(capacity, dtype=wp.vec3, device=device)
        xs.assign(np.vstack([x, np.full((capacity - n, 3), 1e3, np.float32)]))  # beyond `count`: ignored
        builder.build(xs, n, width)
        g = builder.grid
        count, particles = g.count.numpy(), g.particles.numpy()[:n]
        assert count.sum() == n
        start = g.start.numpy()
        key = np.floor(x.astype(np.float64) / width).astype(np.int64) % g.dim
        key = (key[:, 0] * g.dim + key[:, 1]) * g.dim + key[:, 2]
        for c in np.flatnonzero(count)[:400]:
            ids = particles[start[c]: start[c] + count[c]]
            assert list(ids) == sorted(np.flatnonzero(key == c))  # the cell's particles, in id order
        radius, max_out = 0.06, 128
        found = wp.zeros((n, max_out), dtype=int, device=device)
        found_count = wp.zeros(n, dtype=int, device=device)
        wp.launch(neighbours_within, dim=n, inputs=[g, xs, radius, max_out, found, found_count], device=device)
        fc, fo = found_count.numpy(), found.numpy()
        expected = brute_force(x.astype(np.float64), radius)
        assert fc.max() < max_out
        mismatched = [i for i in range(n) if set(fo[i, : fc[i]]) != expected[i] or fc[i] != len(expected[i])]
        # float32 vs float64 distances may disagree exactly at the radius only
        assert len(mismatched) <= 2, mismatched[:5]
        assert sum(len(e) for e in expected) > n // 10  # the close pairs were found


def test_grid_size_follows_capacity_and_refuses_overflow():
    assert [grid_dim(c) for c in (100, 8192, 9000, 65536, 10 ** 7)] == [16, 16, 32, 32, 64]
    assert grid_dim(10 ** 7) == GRID_DIMS[-1]
    import csm_ros.solver.particle_grid as pg

    try:
        pg.GRID_DIMS = (12,)  # 1728 cells: not a whole number of scan blocks
        with pytest.raises(ValueError, match="scan blocks"):
            ParticleGridBuilder(10, "cpu")
    finally:
        pg.GRID_DIMS = GRID_DIMS
    builder = ParticleGridBuilder(10, "cpu")
    with pytest.raises(ValueError, match="capacity"):
        builder.build(wp.zeros(20, dtype=wp.vec3, device="cpu"), 20, 0.1)
