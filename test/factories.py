"""Small scenes built in code for the solver tests (explicit clusters, no clustering run)."""

from __future__ import annotations

import numpy as np

from csm_ros.spec.scene import BodySpec, ClusterSet, SceneSpec, StaticPlane


def range_clusters(points: np.ndarray, centres: np.ndarray, radius: float) -> ClusterSet:
    """Clusters = particles within `radius` of each centre (inverse-square weights); every
    particle not covered joins its nearest centre, so coverage is complete."""
    d2 = ((points[:, None, :] - centres[None, :, :]) ** 2).sum(-1)
    member = d2 <= radius ** 2
    member[np.arange(len(points)), np.argmin(d2, axis=1)] = True
    offsets, parts, weights = [0], [], []
    for c in range(len(centres)):
        idx = np.flatnonzero(member[:, c])
        parts.append(idx)
        weights.append(1.0 / (d2[idx, c] + 1e-4 * radius ** 2))
        offsets.append(offsets[-1] + len(idx))
    return ClusterSet(np.array(offsets, np.int64), np.concatenate(parts).astype(np.int64), np.concatenate(weights))


def lattice_box(size=(1.0, 0.3, 0.3), spacing=0.05, jitter=0.0, seed=0) -> np.ndarray:
    axes = [np.arange(-s / 2, s / 2 + 1e-9, spacing) for s in size]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    if jitter:
        pts = pts + np.random.default_rng(seed).uniform(-jitter, jitter, pts.shape) * spacing
    return pts


def box_scene(size=(1.0, 0.3, 0.3), spacing=0.05, n_clusters=8, radius=None, mass=0.01, seed=0, params=None,
              planes=(), velocity=(0.0, 0.0, 0.0), jitter=0.2, name="box") -> SceneSpec:
    """A jittered lattice box with `n_clusters` overlapping clusters seeded at random particles."""
    pts = lattice_box(size, spacing, jitter, seed)
    rng = np.random.default_rng(seed)
    centres = pts[rng.choice(len(pts), n_clusters, replace=False)]
    radius = radius if radius is not None else 1.6 * (np.prod(size) / n_clusters) ** (1 / 3)
    clusters = range_clusters(pts, centres, radius)
    body = BodySpec(name=name, positions=pts, masses=np.full(len(pts), mass), velocity=velocity, clusters=clusters)
    return SceneSpec(name=name, bodies=[body], params=dict(params or {}), planes=list(planes))


def ground(offset=-0.5) -> StaticPlane:
    return StaticPlane(normal=(0.0, 1.0, 0.0), offset=offset, name="ground")


def deep_inside(a: np.ndarray, b: np.ndarray, spacing: float) -> int:
    """How many points of `a` lie more than `spacing` inside the particle cloud `b`.

    A point at depth d below a flat surface of `b` sees a fraction f(d) of a full ball of radius
    R = 2 spacing filled with `b`'s particles: f = 0.5 at the surface and 0.84 at d = spacing.
    The full count is the median of `b`'s own interior counts.
    """
    radius = 2.0 * spacing

    def counts(q):
        out = np.zeros(len(q), np.int64)
        for i in range(0, len(q), 1024):
            d2 = ((q[i:i + 1024, None, :] - b[None]) ** 2).sum(-1)
            out[i:i + 1024] = (d2 < radius * radius).sum(1)
        return out

    own = counts(b)
    full = np.median(own[own >= np.percentile(own, 75)])
    return int((counts(a) > 0.84 * full).sum())


def poison_after_change(sim, steps: int = 5, particle: int = 3, change=None) -> "np.ndarray":
    """Step `sim` `steps` times, make a parameter change (`change`, default material.stiffness
    0.5), then put a NaN into one particle's velocity, as if a kernel of the coming step had
    blown up. Returns the positions before the change."""
    for _ in range(steps):
        sim.step()
    before = sim.positions()
    sim.update_params(**(change or {"material.stiffness": 0.5}))
    v = sim.state.particle_qd.numpy()
    v[particle] = (np.nan, 0.0, 0.0)
    sim.state.particle_qd.assign(v)
    return before


def step_row_for(sim, h: float, relaxation: float = 1.0):
    """A step row (`kernels/step_row.py`) of `sim`'s parameters with substep length `h` [s]
    and strain-limiting `relaxation`, on its device: for launching a kernel on its own."""
    import warp as wp

    from csm_ros.solver.data.device_params import step_row
    from csm_ros.spec.params import apply_overrides

    params = apply_overrides(sim.params, {"solver.dt": h * int(sim.params.solver_substeps), "solver.relaxation": relaxation})
    row = sim.model.precision.kernels("step_row").StepRow
    return wp.array(step_row(params)[None, :].astype(sim.model.precision.np_real), dtype=row, device=sim.model.device)
