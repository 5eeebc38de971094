"""The contact grid (`ParticleGridBuilder`): every particle sits in its own cell in id order, and
walking the cells around a point (as the contact kernel does) finds exactly the particles a
brute-force search finds, also for scenes wider than the cells allow (the grid wraps) and after
rebuilds with other counts. The kernel's own walk is exercised by the collision tests."""

import numpy as np
import pytest
import warp as wp

from csm_ros.solver.contact import particle_grid
from csm_ros.solver.contact.particle_grid import ParticleGridBuilder

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


def cell_coordinates(builder, x, width):
    """Unwrapped cell coordinates [n, 3] of points x [m] in the last build (its corner)."""
    lower = builder.grid.lower.numpy()[0].astype(np.float64)
    return np.floor((x - lower) / width).astype(np.int64)


def grid_neighbours(builder, x, width, radius):
    """Neighbours within `radius` of every point, read from the built grid's arrays the way the
    contact kernel walks them: the cells overlapping [x - r, x + r], wrapped modulo the shape."""
    g, shape = builder.grid, np.asarray(builder.dims)
    count, start, particles = g.count.numpy(), g.start.numpy(), g.particles.numpy()
    lo = cell_coordinates(builder, x - radius, width)
    hi = cell_coordinates(builder, x + radius, width)
    out = []
    for i in range(len(x)):
        axes = [np.arange(lo[i, a], hi[i, a] + 1) % shape[a] for a in range(3)]
        cells = ((axes[0][:, None, None] * shape[1] + axes[1][None, :, None]) * shape[2]
                 + axes[2][None, None, :]).ravel()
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
@pytest.mark.parametrize("extent", [0.5, 8.0])  # inside the grid / wrapping around it several times
def test_grid_query_finds_what_brute_force_finds(device, extent):
    rng = np.random.default_rng(3)
    capacity, width = 3000, 0.1
    builder = ParticleGridBuilder(capacity, device)
    for n in (2500, 1200, 2900):  # a rebuild with fewer, then more particles leaves nothing stale
        x = rng.uniform(-extent / 2, extent / 2, size=(n, 3)).astype(np.float32)
        x[: n // 10] = x[n // 10: 2 * (n // 10)] + rng.normal(0, 0.01, size=(n // 10, 3))  # close pairs
        xs = wp.zeros(capacity, dtype=wp.vec3, device=device)
        xs.assign(np.vstack([x, np.full((capacity - n, 3), 1e3, np.float32)]))  # beyond `count`: ignored
        builder.build(xs, wp.array([n], dtype=int, device=device), width)  # the live count, on the device
        g = builder.grid
        count, particles = g.count.numpy(), g.particles.numpy()[:n]
        assert count.sum() == n  # (every cell of the last build cleared: only this build's counts)
        used = int(g.used.numpy()[0])
        assert sorted(g.occupied.numpy()[:used]) == list(np.flatnonzero(count))  # (each occupied cell once)
        start = g.start.numpy()
        shape = np.asarray(builder.dims)
        assert np.prod(shape) <= builder.cells and (shape >= 16).all()
        key = cell_coordinates(builder, x.astype(np.float64), width) % shape
        key = (key[:, 0] * shape[1] + key[:, 1]) * shape[2] + key[:, 2]
        for c in np.flatnonzero(count)[:400]:
            ids = particles[start[c]: start[c] + count[c]]
            assert list(ids) == sorted(np.flatnonzero(key == c))  # the cell's particles, in id order
        radius = 0.06
        x64 = x.astype(np.float64)
        found = grid_neighbours(builder, x64, width, radius)
        expected = brute_force(x64, radius)
        assert found == expected
        assert sum(len(e) for e in expected) > n // 10  # the close pairs were found


def test_grid_cells_follow_capacity_and_refuse_short_arrays():
    """`CELLS_PER_PARTICLE` cells per particle of capacity, at least 16**3 (the fewest per axis,
    cubed); positions must cover the capacity."""
    per = particle_grid.CELLS_PER_PARTICLE
    assert [ParticleGridBuilder(c, "cpu").cells for c in (10, 1000, 5000)] == [16 ** 3, 16 ** 3, per * 5000]
    assert ParticleGridBuilder(10, "cpu", cells=20000).cells == 20000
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
    wp.launch(order_cells, dim=n, inputs=[active, g, xw, wp.array(shuffled, dtype=int, device="cpu")],
              device="cpu")
    np.testing.assert_array_equal(g.particles.numpy(), ordered)
    np.testing.assert_array_equal(g.positions.numpy()[:n], x[ordered])


@pytest.mark.parametrize("device", DEVICES)
def test_a_filtered_build_from_group_boxes_keeps_the_grid_and_holds_the_kept_particles(device):
    """A build that takes its bounding box from the boxes of groups of the particles
    (`grid_lower_of_boxes`) places the same grid as one over the particles, bit for bit, and a
    `GridFilter` (a box per group) leaves exactly the particles outside their group's box out
    of every cell (key -1); the kept ones sit in their cells as before."""
    rng = np.random.default_rng(7)
    capacity, n, width, groups = 3000, 2600, 0.1, 5
    x = rng.uniform(-0.8, 0.8, size=(n, 3)).astype(np.float32)
    group = rng.integers(0, groups, n).astype(np.int32) + 3 * capacity  # (ids beyond the slots)
    slot = group % capacity
    used = np.unique(slot).astype(np.int32)
    lower = np.zeros((capacity, 3), np.float32)
    upper = np.zeros((capacity, 3), np.float32)
    for s in used:
        lower[s], upper[s] = x[slot == s].min(0), x[slot == s].max(0)
    keep_lower, keep_upper = lower.copy(), upper.copy()
    keep_upper[used, 0] = 0.5 * (lower[used, 0] + upper[used, 0])  # (each group's lower half in x)
    xs = wp.array(np.vstack([x, np.zeros((capacity - n, 3), np.float32)]), dtype=wp.vec3, device=device)
    active = wp.array([n], dtype=int, device=device)
    arr = lambda a, t=wp.vec3: wp.array(a, dtype=t, device=device)
    plain, boxed = ParticleGridBuilder(capacity, device), ParticleGridBuilder(capacity, device)
    keep = boxed.k.GridFilter()
    keep.on = 1
    keep.group = arr(np.concatenate([group, np.zeros(capacity - n, np.int32)]), int)
    keep.lower, keep.upper = arr(keep_lower), arr(keep_upper)
    used_slots = arr(np.concatenate([used, np.zeros(capacity - len(used), np.int32)]), int)
    plain.build(xs, active, width)
    boxed.build(xs, active, width, keep=keep, boxes=(arr([len(used)], int), used_slots, arr(lower), arr(upper)))
    for name in ("shape", "lower", "bounds"):
        assert (getattr(plain.grid, name).numpy() == getattr(boxed.grid, name).numpy()).all(), name
    kept = x[:, 0] <= keep_upper[slot, 0]
    keys = boxed.grid.keys.numpy()[:n]
    assert 0.3 * n < kept.sum() < 0.7 * n and ((keys >= 0) == kept).all()
    assert (keys[kept] == plain.grid.keys.numpy()[:n][kept]).all()
    count = boxed.grid.count.numpy()
    assert count.sum() == kept.sum()
    particles, start = boxed.grid.particles.numpy(), boxed.grid.start.numpy()
    for c in np.flatnonzero(count)[:300]:
        assert list(particles[start[c]: start[c] + count[c]]) == sorted(np.flatnonzero(kept & (keys == c)))


@pytest.mark.parametrize("filtered", [False, True])
def test_split_cpu_build_leaves_the_grid_of_the_one_thread_count(monkeypatch, filtered):
    """The CPU build of a threaded step (`key_particles`, `count_first_cells`,
    `place_first_cells`, then the scatter and `order_cells`) leaves the grid that one thread's
    count leaves, array for array: the occupied cells in the order of their first particle,
    their starts and counts, every cell's ids in ascending order and their positions; and
    ``grid.first`` back at `NO_PARTICLE` for the next build. Chunk boundaries fall inside
    cells (crowded cells of particles far apart in id order), and twice: a rebuild with fewer
    particles after the first."""
    from csm_ros.solver.step import host_threads

    rng = np.random.default_rng(11)
    capacity, width = 3000, 0.1
    x = rng.uniform(-0.6, 0.6, size=(capacity, 3)).astype(np.float32)
    x[rng.choice(capacity, 400, replace=False)] = rng.uniform(0.01, 0.09, size=(400, 3))  # one crowded cell
    xs = wp.array(x, dtype=wp.vec3, device="cpu")
    one, split = ParticleGridBuilder(capacity, "cpu"), ParticleGridBuilder(capacity, "cpu")
    keep = None
    if filtered:  # (a filter that leaves about half the particles out)
        keep = one.k.GridFilter()
        keep.on = 1
        keep.group = wp.zeros(capacity, dtype=int, device="cpu")
        keep.lower = wp.array([[-0.6, -0.6, -0.6]], dtype=wp.vec3, device="cpu")
        keep.upper = wp.array([[0.6, 0.6, 0.1]], dtype=wp.vec3, device="cpu")
    for n in (capacity, 2221):
        active = wp.array([n], dtype=int, device="cpu")
        one.build(xs, active, width, keep=keep)
        with monkeypatch.context() as m:
            m.setattr(host_threads, "split_parts", lambda: 2)
            split.build(xs, active, width, keep=keep)
        a, b = one.grid, split.grid
        used = int(a.used.numpy()[0])
        assert used == int(b.used.numpy()[0]) and used > 100
        occupied = a.occupied.numpy()[:used]
        np.testing.assert_array_equal(b.occupied.numpy()[:used], occupied)
        for name in ("count", "start"):
            np.testing.assert_array_equal(getattr(b, name).numpy()[occupied], getattr(a, name).numpy()[occupied])
        held = int(a.count.numpy()[occupied].sum())
        assert held > (0.3 if filtered else 0.99) * n and a.count.numpy().max() >= 100
        np.testing.assert_array_equal(b.keys.numpy()[:n], a.keys.numpy()[:n])
        np.testing.assert_array_equal(b.particles.numpy()[:held], a.particles.numpy()[:held])
        np.testing.assert_array_equal(b.positions.numpy()[:held], a.positions.numpy()[:held])
        assert (b.first.numpy() == int(split.k.NO_PARTICLE)).all()
        chunks = -(-n // int(split.k.GRID_CHUNK))  # (the chunk passes ran: their counts add up)
        assert tuple(split._chunk_counts.numpy()[:chunks].sum(0)) == (used, held)
