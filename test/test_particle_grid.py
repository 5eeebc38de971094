"""The contact grid (`ParticleGridBuilder`): every particle sits in its own cell in id order, and
walking the cells around a point (as the contact kernel does) finds exactly the particles a
brute-force search finds, also for scenes wider than the wrapped grid and after rebuilds with
other counts. The kernel's own walk is exercised by the collision tests."""

import numpy as np
import pytest
import warp as wp

from csm_ros.solver.contact.particle_grid import GRID_DIMS, ParticleGridBuilder, grid_dim

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


def grid_neighbours(g, x, width, radius):
    """Neighbours within `radius` of every point, read from the built grid's arrays the way the
    contact kernel walks them: the cells overlapping [x - r, x + r], wrapped modulo dim."""
    count, start, particles = g.count.numpy(), g.start.numpy(), g.particles.numpy()
    lo = np.floor((x - radius) / width).astype(np.int64)
    hi = np.floor((x + radius) / width).astype(np.int64)
    out = []
    for i in range(len(x)):
        axes = [np.arange(lo[i, a], hi[i, a] + 1) % g.dim for a in range(3)]
        cells = ((axes[0][:, None, None] * g.dim + axes[1][None, :, None]) * g.dim + axes[2][None, None, :]).ravel()
        cand = np.concatenate([particles[start[c]: start[c] + count[c]] for c in cells])
        assert len(cand) == len(set(cand))  # no cell visited twice
        d = np.linalg.norm(x[cand] - x[i], axis=1)
        out.append(set(cand[(d < radius) & (cand != i)]))
    return out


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
        builder.build(xs, wp.array([n], dtype=int, device=device), width)  # the live count, on the device
        g = builder.grid
        count, particles = g.count.numpy(), g.particles.numpy()[:n]
        assert count.sum() == n
        start = g.start.numpy()
        key = np.floor(x.astype(np.float64) / width).astype(np.int64) % g.dim
        key = (key[:, 0] * g.dim + key[:, 1]) * g.dim + key[:, 2]
        for c in np.flatnonzero(count)[:400]:
            ids = particles[start[c]: start[c] + count[c]]
            assert list(ids) == sorted(np.flatnonzero(key == c))  # the cell's particles, in id order
        radius = 0.06
        x64 = x.astype(np.float64)
        found = grid_neighbours(g, x64, width, radius)
        expected = brute_force(x64, radius)
        assert found == expected
        assert sum(len(e) for e in expected) > n // 10  # the close pairs were found


def test_grid_size_follows_capacity_and_refuses_short_arrays():
    assert [grid_dim(c) for c in (100, 8192, 9000, 65536, 10 ** 7)] == [16, 16, 32, 32, 64]
    assert grid_dim(10 ** 7) == GRID_DIMS[-1]
    import csm_ros.solver.contact.particle_grid as pg

    try:
        pg.GRID_DIMS = (12,)  # 1728 cells: the scan takes any cell count
        assert ParticleGridBuilder(10, "cpu").grid.dim == 12
    finally:
        pg.GRID_DIMS = GRID_DIMS
    builder = ParticleGridBuilder(10, "cpu")
    with pytest.raises(ValueError, match="capacity"):  # positions must cover the capacity
        builder.build(wp.zeros(5, dtype=wp.vec3, device="cpu"), wp.array([5], dtype=int, device="cpu"), 0.1)


def test_order_cells_sorts_every_cell_whatever_order_the_scatter_left():
    """On CUDA the scatter's atomic slots leave each cell in any order; `order_cells` puts every
    cell in id order (here on the CPU, from cells shuffled on purpose, a crowded one included)."""
    from csm_ros.solver.kernels.particle_grid import order_cells

    rng = np.random.default_rng(5)
    n, width = 900, 0.1
    x = rng.uniform(-0.4, 0.4, size=(n, 3)).astype(np.float32)
    x[:120] = rng.uniform(0.01, 0.09, size=(120, 3))  # 120 particles in one cell
    builder = ParticleGridBuilder(n, "cpu")
    active = wp.array([n], dtype=int, device="cpu")
    xw = wp.array(x, dtype=wp.vec3, device="cpu")
    builder.build(xw, active, width)
    g = builder.grid
    ordered = g.particles.numpy().copy()
    np.testing.assert_array_equal(g.positions.numpy()[:n], x[ordered])  # the cells' positions, in cell order
    count, start = g.count.numpy(), g.start.numpy()
    assert count.max() >= 120
    shuffled = ordered.copy()
    for c in np.flatnonzero(count > 1):
        seg = shuffled[start[c]: start[c] + count[c]]
        shuffled[start[c]: start[c] + count[c]] = rng.permutation(seg)
    assert not np.array_equal(shuffled, ordered)
    g.particles.zero_()
    g.positions.zero_()
    wp.launch(order_cells, dim=n, inputs=[active, g, xw, builder._key, wp.array(shuffled, dtype=int, device="cpu")],
              device="cpu")
    np.testing.assert_array_equal(g.particles.numpy(), ordered)
    np.testing.assert_array_equal(g.positions.numpy()[:n], x[ordered])
