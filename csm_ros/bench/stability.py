"""``csm_bench stability``: hard cases where shape-matching solvers usually break.

Each case in `CASES` builds a small scene (tens to a few hundred particles), runs it and checks
three things: the state stays finite, nothing raises, and the kinetic energy stays below a bound
argued from the energy that can physically enter the system:

* ``E0``: initial kinetic energy.
* deformation: a particle displaced by ``d`` from its goal (rest shape, or the allowed side of
  a plane) is moved back within one (sub)step at most, which is a velocity of at most ``d / h``
  (``h`` = dt / substeps); so ``0.5 * M * (d / h)**2`` bounds what an initial deformation, an
  inverted rest shape, a start inside a plane or a squeezing plane can release.
* impulses: ``0.5 * M * |dv|**2`` per impulse (the whole mass: an upper bound).
* kinematic drivers (projectiles, moving / twisting planes): touched particles move at most
  at the driver's surface speed ``u``, plus what they push through (``2 u``); ``0.5 * M * (2 u)**2``.
* gravity: with a ground plane below, at most ``M * |g| * H`` (H: height of the highest particle
  above the ground); without one, free fall adds at most ``|g| * t`` to every velocity.

The velocity-like terms add in the mass-weighted velocity norm (triangle inequality), so the
bound is ``S * ((sum_k sqrt(E_k) + sqrt(M / 2) * |g| * t)**2 + M * |g| * H)`` with a safety
factor ``S`` (`SAFETY`). A solver that injects energy (an explosion) exceeds it within a few
steps; a finite but wrong state that stays inside it is not caught here (that is the accuracy
benchmark's job).

``run_case(name)`` returns a dict; ``main`` prints a table (``--case``, ``--json``, ``--markdown``).
"""

from __future__ import annotations

import argparse
import inspect
import math
import time
import warnings
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from csm_ros.spec.params import PARAM_SPECS, VECTOR_LENGTH
from csm_ros.spec.scene import BodySpec, ClusteringSpec, ClusterSet, SceneSpec, StaticPlane

#: Safety factor on the physically argued kinetic-energy bound.
SAFETY = 2.0
#: Allowed factor over a case's `Case.observed_peak` (peaks measured 2026-12-17 at 210fc7d on the CPU;
#: round-off and CPU differences stay far below it).
PEAK_MARGIN = 5.0
#: Mass of every particle in the generated bodies [kg].
PARTICLE_MASS = 0.01
G = (0.0, -9.81, 0.0)
NO_G = (0.0, 0.0, 0.0)


# -------------------------------------------------------------------------------------------------
# geometry helpers (bodies built in code; clusters explicit where the case is about clusters)

def lattice(size, spacing: float, *, jitter: float = 0.0, seed: int = 0, center=(0.0, 0.0, 0.0)) -> np.ndarray:
    """Points of a box lattice [m], optionally jittered by `jitter` * spacing."""
    axes = [np.arange(-s / 2.0, s / 2.0 + 1e-9 * spacing, spacing) if s > 0 else np.zeros(1) for s in size]
    pts = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    if jitter:
        pts = pts + np.random.default_rng(seed).uniform(-jitter, jitter, pts.shape) * spacing
    return pts + np.asarray(center, np.float64)


def clusters_from_members(members) -> ClusterSet:
    """Explicit clusters with unit weights from lists of particle indices."""
    members = [np.asarray(list(m), np.int64) for m in members]
    offsets = np.cumsum([0] + [len(m) for m in members]).astype(np.int64)
    parts = np.concatenate(members)
    return ClusterSet(offsets, parts, np.ones(len(parts)))


def ball_clusters(points: np.ndarray, n: int, radius: float, seed: int = 0) -> ClusterSet:
    """Clusters of the points within `radius` of `n` random centres; uncovered points join
    their nearest centre."""
    rng = np.random.default_rng(seed)
    centres = points[rng.choice(len(points), n, replace=False)]
    d = np.linalg.norm(points[:, None, :] - centres[None, :, :], axis=2)
    inside = d <= radius
    inside[np.arange(len(points)), np.argmin(d, axis=1)] = True
    return clusters_from_members([np.flatnonzero(inside[:, c]) for c in range(n)])


def body(points, *, clusters: ClusterSet | None = None, n_clusters: int = 6, radius: float = 0.2,
         velocity=(0.0, 0.0, 0.0), name: str = "body") -> BodySpec:
    points = np.asarray(points, np.float64)
    clusters = clusters if clusters is not None else ball_clusters(points, min(n_clusters, len(points)), radius)
    return BodySpec(name=name, positions=points, masses=np.full(len(points), PARTICLE_MASS),
                    velocity=tuple(velocity), clusters=clusters, clustering=ClusteringSpec())


def ground(offset: float = -0.5) -> StaticPlane:
    return StaticPlane(normal=(0.0, 1.0, 0.0), offset=offset, name="ground")


def box_body(size=(0.6, 0.2, 0.2), spacing=0.05, **kw) -> BodySpec:
    jitter = kw.pop("jitter", 0.1)
    center = kw.pop("center", (0.0, 0.0, 0.0))
    return body(lattice(size, spacing, jitter=jitter, center=center), **kw)


# -------------------------------------------------------------------------------------------------
# the case description and the runner


@dataclass
class Setup:
    """What a case builder returns.

    Attributes:
        sim: the simulation, ready to step.
        energy: velocity-like energy terms [J] (added in the velocity norm), by name.
        ground_height: height H [m] of the highest particle above a ground plane under gravity
            (gravity then adds at most M |g| H); None: free fall (adds |g| t to velocities).
        per_step: called as ``per_step(sim, k)`` before step k (0-based); commands, parameters.
        check: called as ``check(sim)`` after the run; returns a list of failed-check notes.
        notes: free text for the table.
        scale: factor on the whole bound; (h_max / h_min)^2 when the step size h changes during
            the run (the shape-matching restoring stiffness is alpha m / h^2, so a deformation
            stored at h_max holds (h_max / h_min)^2 times more energy at h_min).
    """

    sim: object
    energy: dict = field(default_factory=dict)
    ground_height: float | None = None
    per_step: Callable | None = None
    check: Callable | None = None
    notes: str = ""
    scale: float = 1.0


@dataclass
class Case:
    """A named stability case.

    Attributes:
        name: unique name (``--case``).
        description: one line for the table.
        build: ``build(device, steps) -> Setup``.
        steps: steps of the benchmark run.
        test_steps: steps of the pytest run (None: `steps`).
        expect_warning: a RuntimeWarning message part the run must produce (or None).
        allow_warning: a RuntimeWarning message part the run may produce (or None).
        check_every: kinetic energy and finiteness are checked every this many steps.
        known_bug: a solver bug this case reproduces (the test expects it to fail); None.
        observed_peak: for cases whose physical bound lies far above what the run reaches (the
            energy of a driver or impulse spread over the whole mass), the largest kinetic
            energy measured [J] (benchmarks/STABILITY.md); the run must stay below
            `PEAK_MARGIN` times it, so an explosion well inside the physical bound still fails.
    """

    name: str
    description: str
    build: Callable
    steps: int
    test_steps: int | None = None
    expect_warning: str | None = None
    allow_warning: str | None = None
    check_every: int = 1
    known_bug: str | None = None
    observed_peak: float | None = None


def make_sim(scene: SceneSpec, device: str, **overrides):
    from csm_ros.solver import Simulation, scene_params

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # rank-deficient rest shapes: expected here
        return Simulation(scene, scene_params(scene, overrides={"solver.device": device, **overrides}))


def host_masses(sim) -> np.ndarray:
    return sim.state.topology.particle_mass.numpy()[: sim.particle_count].astype(np.float64)


def kinetic_energy(sim) -> float:
    v = sim.velocities().astype(np.float64)
    return float(0.5 * np.sum(host_masses(sim) * np.sum(v * v, axis=1)))


def rest_positions(sim) -> np.ndarray:
    return sim.state.topology.rest_positions.numpy()[: sim.particle_count].astype(np.float64)


def set_state(sim, positions=None, velocities=None) -> None:
    """Overwrite the current positions / velocities (host arrays [n, 3])."""
    n = sim.particle_count
    for arr, values in ((sim.state.particle_q, positions), (sim.state.particle_qd, velocities)):
        if values is None:
            continue
        full = arr.numpy()
        full[:n] = np.asarray(values, np.float32)
        arr.assign(full)


def step_size(sim) -> float:
    return float(sim.params.solver_dt) / int(sim.params.solver_substeps)


def deformation_energy(sim, displacement: float, h: float | None = None) -> float:
    """0.5 M (d / h)^2: the most a displacement d can release in one (sub)step h."""
    h = step_size(sim) if h is None else h
    return 0.5 * float(host_masses(sim).sum()) * (displacement / h) ** 2


def start_deformation(sim) -> float:
    """Largest distance of a particle from its rest position [m] (an upper bound on how far
    it is from its goal, up to the body's rigid motion, which the rest shape already holds)."""
    x = sim.positions().astype(np.float64)
    return float(np.linalg.norm(x - rest_positions(sim), axis=1).max())


def initial_terms(sim, **extra) -> dict:
    """E0 and the start deformation, plus `extra` velocity-like terms [J]."""
    terms = {"initial_kinetic": kinetic_energy(sim), "start_deformation": deformation_energy(sim, start_deformation(sim))}
    terms.update(extra)
    return terms


def height_above(sim, plane_offset: float) -> float:
    return max(0.0, float(sim.positions()[:, 1].max()) - plane_offset)


#: Velocity noise of float32 state [m/s]: its energy is added to every bound (a body at rest
#: is never exactly at rest).
NOISE_SPEED = 1e-3


def energy_bound(setup: Setup, mass: float, gravity, t: float) -> float:
    g = float(np.linalg.norm(gravity))
    root = sum(math.sqrt(max(e, 0.0)) for e in setup.energy.values())
    root += math.sqrt(0.5 * mass) * NOISE_SPEED
    if setup.ground_height is None:
        root += math.sqrt(0.5 * mass) * g * t
        potential = 0.0
    else:
        potential = mass * g * setup.ground_height
    return SAFETY * setup.scale * (root * root + potential)


def _call_with_time(fn, *args, sim_time: float):
    """Call a Control method, passing ``time=`` when it takes one."""
    if "time" in inspect.signature(fn).parameters:
        return fn(*args, time=sim_time)
    return fn(*args)


# -------------------------------------------------------------------------------------------------
# cases


def _coplanar(device, steps):
    pts = lattice((0.6, 0.6, 0.0), 0.05)
    blocks = [np.flatnonzero((np.floor((pts[:, 0] + 0.3) / 0.2) == i) | (np.floor((pts[:, 1] + 0.3) / 0.2) == j))
              for i, j in ((0, 0), (1, 1), (2, 2), (0, 2), (2, 0))]
    covered = np.zeros(len(pts), bool)
    for b in blocks:
        covered[b] = True
    blocks.append(np.flatnonzero(~covered))
    blocks = [b for b in blocks if len(b)]
    sim = make_sim(SceneSpec("coplanar", [body(pts, clusters=clusters_from_members(blocks))]), device,
                   **{"solver.gravity": NO_G})
    rng = np.random.default_rng(1)
    set_state(sim, positions=pts + rng.normal(0.0, 0.01, pts.shape))
    return Setup(sim, initial_terms(sim), notes="flat sheet z = 0, every cluster coplanar, jittered 1 cm")


def _collinear(device, steps):
    pts = np.c_[np.linspace(0.0, 1.0, 40), np.zeros(40), np.zeros(40)]
    members = [range(s, min(s + 12, 40)) for s in range(0, 40, 8)]
    sim = make_sim(SceneSpec("collinear", [body(pts, clusters=clusters_from_members(members))]), device,
                   **{"solver.gravity": NO_G})
    set_state(sim, positions=pts + np.random.default_rng(2).normal(0.0, 0.01, pts.shape))
    return Setup(sim, initial_terms(sim), notes="40 particles on a line, clusters of 12, jittered 1 cm")


def _tiny_clusters(device, steps):
    pts = lattice((0.4, 0.1, 0.1), 0.05, jitter=0.1)
    n = len(pts)
    members, i, k = [], 0, 0
    while i < n:  # consecutive clusters of 1, 2, 3, 1, 2, 3 ... members, overlapping by one
        size = k % 3 + 1
        members.append(range(max(0, i - (1 if size > 1 else 0)), min(n, i + size)))
        i, k = i + size, k + 1
    sim = make_sim(SceneSpec("tiny_clusters", [body(pts, clusters=clusters_from_members(members))], planes=[ground(-0.3)]),
                   device, **{"solver.gravity": G})
    return Setup(sim, initial_terms(sim), ground_height=height_above(sim, -0.3),
                 notes=f"{len(members)} clusters of 1-3 members, falling on the ground")


def _mirrored(device, steps):
    b = box_body(n_clusters=6, radius=0.25)
    sim = make_sim(SceneSpec("mirrored", [b]), device, **{"solver.gravity": NO_G})
    x = b.positions.copy()
    x[:, 0] = 2.0 * x[:, 0].mean() - x[:, 0]
    set_state(sim, positions=x)
    return Setup(sim, initial_terms(sim), notes="start mirrored in x: every cluster inverted")


def _coincident(device, steps):
    pts = np.concatenate([np.full((30, 3), 0.1), lattice((0.15, 0.15, 0.15), 0.05)])
    members = [range(0, 30), range(20, 40), range(30, len(pts)), range(0, len(pts))]
    sim = make_sim(SceneSpec("coincident", [body(pts, clusters=clusters_from_members(members))], planes=[ground(-0.3)]),
                   device, **{"solver.gravity": G})
    return Setup(sim, initial_terms(sim), ground_height=height_above(sim, -0.3),
                 notes="30 particles at one point, clusters mixing them with a small cube")


def _collapsed(device, steps):
    b = box_body(n_clusters=6, radius=0.25)
    sim = make_sim(SceneSpec("collapsed", [b]), device, **{"solver.gravity": NO_G})
    set_state(sim, positions=np.repeat(b.positions.mean(0, keepdims=True), len(b.positions), 0))
    return Setup(sim, initial_terms(sim), notes="every particle starts at the centre of mass (A_pq = 0)")


def _large_dt(device, steps):
    b = box_body(jitter=0.3)
    sim = make_sim(SceneSpec("large_dt", [b], planes=[ground(-0.3)]), device,
                   **{"solver.dt": 0.05, "material.stiffness": 1.0, "solver.gravity": G})
    return Setup(sim, initial_terms(sim), ground_height=height_above(sim, -0.3),
                 notes="dt 0.05 s, stiffness 1, jittered 30 %, ground")


def _impulse(device, steps):
    b = box_body()
    sim = make_sim(SceneSpec("impulse", [b]), device, **{"solver.gravity": NO_G})
    mass = float(host_masses(sim).sum())
    dv = 1.0e3

    def per_step(sim, k):
        if k == 10:
            sim.control.add_impulse((0.3, 0.0, 0.0), 0.1, (dv, 0.0, 0.0))

    return Setup(sim, initial_terms(sim, impulse=0.5 * mass * dv * dv), per_step=per_step,
                 notes="1e3 m/s impulse on the +x end at step 10")


def _shatter(device, steps):
    b = box_body(size=(1.0, 0.3, 0.3), n_clusters=8, radius=0.25, velocity=(0.0, -5.0, 0.0))
    sim = make_sim(SceneSpec("shatter", [b], planes=[ground(-0.3)]), device,
                   **{"solver.gravity": G, "fracture.enabled": True, "fracture.toughness": 0.0,
                      "fracture.delay_repeated": False})
    return Setup(sim, initial_terms(sim), ground_height=height_above(sim, -0.3),
                 check=lambda sim: [] if sim.cluster_count > 8 else [f"no fracture ({sim.cluster_count} clusters)"],
                 notes="toughness 0: every cluster splits until the fracture buffers are exhausted")


def _planes_closing(device, steps):
    b = box_body(size=(0.6, 0.2, 0.2))
    sim = make_sim(SceneSpec("planes", [b]), device, **{"solver.gravity": NO_G})
    speed, start = 0.5, 0.35
    close_step = int(round(start / speed / step_size(sim)))
    c = sim.control

    def per_step(sim, k):
        if k == 0:
            _call_with_time(c.set_plane, "left", (-start, 0, 0), (1, 0, 0), (speed, 0, 0), sim_time=sim.time)
            _call_with_time(c.set_plane, "right", (start, 0, 0), (-1, 0, 0), (-speed, 0, 0), sim_time=sim.time)
        elif k == close_step:  # zero gap: both planes at x = 0, stopped
            _call_with_time(c.set_plane, "left", (0, 0, 0), (1, 0, 0), (0, 0, 0), sim_time=sim.time)
            _call_with_time(c.set_plane, "right", (0, 0, 0), (-1, 0, 0), (0, 0, 0), sim_time=sim.time)

    def check(sim):
        width = float(np.ptp(sim.positions()[:, 0]))
        return [] if width < 0.1 else [f"the planes did not squeeze the body (x extent {width:.3f} m)"]

    return Setup(sim, initial_terms(sim, planes=0.5 * float(host_masses(sim).sum()) * (2 * 2 * speed) ** 2,
                                    squeeze=deformation_energy(sim, 0.6)),
                 per_step=per_step, check=check,
                 notes=f"barrier planes x = -/+{start} m closing at {speed} m/s each, stopped at zero gap (step {close_step})")


def _twist(device, steps):
    omega = 2.0 * math.pi  # one turn per second
    b = box_body(size=(1.0, 0.2, 0.2), n_clusters=10, radius=0.2)
    scene = SceneSpec("twist", [b], interactions=[
        {"type": "twisting_plane", "name": "twist", "normal": (1.0, 0.0, 0.0), "offset": 0.4,
         "angular_velocity": omega},
        {"type": "constraint_plane", "name": "hold", "normal": (-1.0, 0.0, 0.0), "offset": 0.4}])
    sim = make_sim(scene, device, **{"solver.gravity": NO_G})
    r = float(np.linalg.norm(b.positions[:, 1:], axis=1).max())
    held = np.flatnonzero(b.positions[:, 0] > 0.4)
    quarter = int(round(0.25 / step_size(sim)))
    seen = {}

    def per_step(sim, k):
        if k == quarter:  # a quarter turn done: the held end must have turned by 90 degrees
            seen["x"] = sim.positions()[held].astype(np.float64)

    def check(sim):
        if "x" not in seen:
            return ["run shorter than a quarter turn"]
        y0 = b.positions[held, 1:] - b.positions[held, 1:].mean(0)
        y1 = seen["x"][:, 1:] - seen["x"][:, 1:].mean(0)
        cross = float(np.sum(y0[:, 0] * y1[:, 1] - y0[:, 1] * y1[:, 0]))
        dot = float(np.sum(y0 * y1))
        angle = math.degrees(math.atan2(cross, dot))
        return [] if abs(angle - 90.0) < 10.0 else [f"held end turned {angle:.1f} deg after a quarter turn, not 90"]

    turns = steps * step_size(sim) * omega / (2 * math.pi)
    return Setup(sim, initial_terms(sim, drive=0.5 * float(host_masses(sim).sum()) * (2 * omega * r) ** 2,
                                    twist=deformation_energy(sim, 2.0 * r)),
                 per_step=per_step, check=check,
                 notes=f"twisting plane at 1 turn/s, other end held: {turns:.1f} turns")


def _long_elastic(device, steps):
    b = box_body(size=(0.15, 0.1, 0.1), spacing=0.05, n_clusters=3, radius=0.1, jitter=0.05)
    sim = make_sim(SceneSpec("long_elastic", [b]), device, **{"solver.gravity": NO_G, "material.stiffness": 0.5})
    x = b.positions - b.positions.mean(0)
    spin = np.cross(np.array([0.0, 0.0, 2.0]), x)  # 2 rad/s about z
    set_state(sim, velocities=spin)
    return Setup(sim, initial_terms(sim), notes=f"{len(x)} particles spinning at 2 rad/s, elastic, no damping")


PARAM_SWEEP = {  # (low, high) for the every-step random values (heavy ends capped for time)
    "solver.dt": (0.01, 0.02), "solver.substeps": (1, 2), "solver.constraint_iterations": (0, 8),
    "solver.relaxation": (0.01, 1.0), "material.stiffness": (0.0, 2.0), "material.damping": (0.0, 1.0),
    "material.max_stretch": (0.0, 10.0), "material.yield": (0.0, 1.0), "material.flow_rate": (0.0, 100.0),
    "material.hardening": (-10.0, 100.0), "fracture.toughness": (0.0, 0.5), "fracture.toughness_boost": (0.0, 10.0),
    "fracture.outlier_threshold": (0.0, 10.0), "fracture.min_cluster_size": (1, 8), "contact.friction": (0.0, 1.0),
    "contact.restitution": (0.0, 1.0),
}


def _params_every_step(device, steps):
    b = box_body(size=(0.6, 0.3, 0.3), n_clusters=12, radius=0.15)
    sim = make_sim(SceneSpec("params_every_step", [b], planes=[ground(-0.3)]), device,
                   **{"solver.gravity": G, "fracture.enabled": True, "fracture.toughness": 0.05})
    rng = np.random.default_rng(7)
    h_min = PARAM_SWEEP["solver.dt"][0] / PARAM_SWEEP["solver.substeps"][1]
    h_max = PARAM_SWEEP["solver.dt"][1] / PARAM_SWEEP["solver.substeps"][0]

    def per_step(sim, k):
        values = {}
        for name, (lo, hi) in PARAM_SWEEP.items():
            values[name] = int(rng.integers(lo, hi + 1)) if isinstance(lo, int) else float(rng.uniform(lo, hi))
        values["fracture.enabled"] = bool(rng.random() < 0.9)
        values["fracture.delay_repeated"] = bool(rng.random() < 0.5)
        if rng.random() < 0.2:
            values["material.yield"] = math.inf  # plasticity stage appears / disappears
        sim.update_params(**values)

    terms = initial_terms(sim)
    terms["start_deformation"] = deformation_energy(sim, start_deformation(sim), h_min)
    return Setup(sim, terms, ground_height=height_above(sim, -0.3), per_step=per_step, scale=(h_max / h_min) ** 2,
                 notes=f"{len(PARAM_SWEEP) + 2} parameters set to random in-range values before every step")


def _dt_flip(pair):
    def build(device, steps):
        b = box_body(size=(0.6, 0.3, 0.3), n_clusters=6, radius=0.2)
        sim = make_sim(SceneSpec("dt_flip", [b], planes=[ground(-0.5)]), device,
                       **{"solver.gravity": G, "material.damping": 0.1, "solver.constraint_iterations": 8,
                          "solver.relaxation": 0.3})

        def per_step(sim, k):
            sim.update_params(**{"solver.dt": pair[k % 2]})

        return Setup(sim, initial_terms(sim), ground_height=height_above(sim, -0.5), per_step=per_step,
                     check=lambda sim: [] if sim.recoveries == 0 else [f"{sim.recoveries} non-finite recoveries"],
                     notes=f"dt switched between {pair[0]:g} and {pair[1]:g} s every step, falling onto the ground")
    return build


def _enormous_projectile(device, steps):
    b = box_body()
    sim = make_sim(SceneSpec("enormous_projectile", [b]), device, **{"solver.gravity": NO_G})
    speed, radius, scale = 30.0, 10.0, 1.0

    def per_step(sim, k):
        if k == 0:
            sim.control.add_projectile((radius + 1.0, 0.0, 0.0), (-speed, 0.0, 0.0), radius, scale, time=sim.time)

    mass = float(host_masses(sim).sum())
    return Setup(sim, initial_terms(sim, projectile=0.5 * mass * (2.0 * speed * (1.0 + scale)) ** 2),
                 per_step=per_step, notes=f"projectile radius {radius} m (body 0.6 m) at {speed} m/s, momentum scale {scale}")


def _many_projectiles(device, steps):
    b = box_body()
    sim = make_sim(SceneSpec("many_projectiles", [b]), device, **{"solver.gravity": NO_G})
    rng = np.random.default_rng(3)
    speed, scale = 20.0, 0.5

    def per_step(sim, k):
        if k == 0:
            for _ in range(40):
                d = rng.normal(size=3)
                d /= np.linalg.norm(d)
                sim.control.add_projectile(tuple(1.0 * d), tuple(-speed * d), 0.05, scale, time=sim.time)

    mass = float(host_masses(sim).sum())
    return Setup(sim, initial_terms(sim, projectiles=0.5 * mass * (2.0 * speed * (1.0 + scale)) ** 2),
                 per_step=per_step, notes=f"40 projectiles r 5 cm from all sides at {speed} m/s")


def _inside_plane(device, steps):
    b = box_body(size=(0.4, 0.4, 0.2), center=(0.0, 0.0, 0.0))
    sim = make_sim(SceneSpec("inside_plane", [b], planes=[ground(0.0)]), device, **{"solver.gravity": G})
    depth = float(-b.positions[:, 1].min())
    terms = initial_terms(sim, plane_depth=deformation_energy(sim, depth))
    return Setup(sim, terms, ground_height=height_above(sim, float(b.positions[:, 1].min())),
                 notes=f"body centred on the ground plane: half of it ({depth:.2f} m deep) starts inside")


def _ground_impact(device, steps):
    b = box_body(center=(0.0, 0.0, 0.0), velocity=(0.0, -100.0, 0.0))
    sim = make_sim(SceneSpec("ground_impact", [b], planes=[ground(-0.3)]), device, **{"solver.gravity": G})
    return Setup(sim, initial_terms(sim), ground_height=height_above(sim, -0.3),
                 check=lambda sim: [] if sim.positions()[:, 1].min() > -0.3 - 0.05 else
                 [f"tunnelled through the ground (y min {sim.positions()[:, 1].min():.2f} m)"],
                 notes="falling at 100 m/s onto the ground (6 body heights per step)")


def _stretched(device, steps):
    b = box_body(n_clusters=6, radius=0.25)
    scene = SceneSpec("stretched", [b], initial_stretch=(3.0, 0.3, 1.0))
    sim = make_sim(scene, device, **{"solver.gravity": NO_G})
    return Setup(sim, initial_terms(sim), notes="initial stretch (3, 0.3, 1)")


def _overrelaxed(device, steps):
    b = box_body(jitter=0.3)
    sim = make_sim(SceneSpec("overrelaxed", [b]), device,
                   **{"solver.gravity": NO_G, "material.stiffness": 2.0, "material.damping": 0.0,
                      "material.max_stretch": 10.0})
    set_state(sim, positions=b.positions + np.random.default_rng(5).normal(0.0, 0.01, b.positions.shape))
    return Setup(sim, initial_terms(sim), notes="stiffness 2 (over-relaxed), no damping, no strain limit, start perturbed 1 cm")


def _plastic(device, steps):
    b = box_body(n_clusters=8, radius=0.2)
    sim = make_sim(SceneSpec("plastic", [b]), device,
                   **{"solver.gravity": NO_G, "material.yield": 0.0, "material.flow_rate": 100.0,
                      "material.hardening": -10.0})
    count = max(1, steps // 30)
    mass = float(host_masses(sim).sum())

    def per_step(sim, k):
        if k % 30 == 0:
            sign = 1.0 if (k // 30) % 2 == 0 else -1.0
            sim.control.add_impulse((0.3, 0.0, 0.0), 0.15, (0.0, 5.0 * sign, 0.0), (0.0, 0.0, 5.0))

    dv = 5.0 + 5.0 * 0.4  # linear plus angular times the largest lever arm (< 0.4 m)
    terms = initial_terms(sim, impulses=count ** 2 * 0.5 * mass * dv * dv)
    return Setup(sim, terms, per_step=per_step, notes="yield 0, flow rate 100, hardening -10, bending impulses every 30 steps")


def _spin_fracture(device, steps):
    b = box_body(size=(0.6, 0.3, 0.3), n_clusters=12, radius=0.15)
    sim = make_sim(SceneSpec("spin_fracture", [b]), device,
                   **{"solver.gravity": NO_G, "fracture.enabled": True, "fracture.toughness": 0.1})
    x = b.positions - b.positions.mean(0)
    set_state(sim, velocities=np.cross(np.array([0.0, 30.0, 0.0]), x))
    return Setup(sim, initial_terms(sim), notes="spinning at 30 rad/s with toughness 0.1: flies apart")


def _fractured_in_a_box(device, steps):
    b = box_body(size=(0.6, 0.3, 0.3), n_clusters=12, radius=0.15)
    walls = [StaticPlane(normal=tuple(sign * np.eye(3)[axis]), offset=-0.5, name=f"wall_{axis}_{int(sign)}")
             for axis in range(3) for sign in (1.0, -1.0)]
    sim = make_sim(SceneSpec("fractured_in_a_box", [b], planes=walls), device,
                   **{"solver.gravity": NO_G, "fracture.enabled": True, "fracture.toughness": 0.05,
                      "material.damping": 0.0, "contact.restitution": 0.5})
    x = b.positions - b.positions.mean(0)
    set_state(sim, velocities=np.cross(np.array([0.0, 20.0, 0.0]), x))
    settle = 120  # steps of fracture; then the pieces only collide with each other and the walls
    seen = {}

    def per_step(sim, k):
        if k == settle:
            sim.update_params(**{"fracture.enabled": False})
            seen["start"] = kinetic_energy(sim)
            seen["pieces"] = sim.solver.fragment_count
        elif k > settle and k % 50 == 0:
            seen["peak"] = max(seen.get("peak", 0.0), kinetic_energy(sim))

    def check(sim):
        notes = []
        if seen.get("pieces", 1) < 3:
            notes.append(f"only {seen.get('pieces')} pieces: nothing to collide")
        # static walls and contacts do no work: after the fracture the kinetic energy may only
        # fall (5 % for the elastic energy still stored in the pieces)
        if seen.get("peak", 0.0) > 1.05 * seen.get("start", 0.0):
            notes.append(f"kinetic energy grew from {seen['start']:.4g} J to {seen['peak']:.4g} J without external work")
        return notes

    return Setup(sim, initial_terms(sim), per_step=per_step, check=check,
                 notes="shattered by a 20 rad/s spin inside six walls, then fracture off: pieces collide, no gravity")


def _tiny_body(device, steps):
    pts = lattice((1e-4, 1e-4, 1e-4), 2.5e-5, jitter=0.2)
    sim = make_sim(SceneSpec("tiny_body", [body(pts, n_clusters=4, radius=6e-5)]), device, **{"solver.gravity": NO_G})
    set_state(sim, positions=pts + np.random.default_rng(4).normal(0.0, 5e-6, pts.shape))
    return Setup(sim, initial_terms(sim), notes="body 0.1 mm across (A_pq ~ 1e-10)")


def _huge_body(device, steps):
    pts = lattice((100.0, 40.0, 40.0), 20.0, jitter=0.1, center=(0.0, 1000.0, 0.0))
    sim = make_sim(SceneSpec("huge_body", [body(pts, n_clusters=4, radius=50.0)], planes=[ground(950.0)]), device,
                   **{"solver.gravity": G})
    return Setup(sim, initial_terms(sim), ground_height=height_above(sim, 950.0),
                 notes="body 100 m across, 1 km above the origin (float32 positions)")


def _param_ends(end: str):
    def build(device, steps):
        values = {}
        for spec in PARAM_SPECS:
            if spec.name in ("scene", "solver.device") or spec.kind == "str":
                continue
            if spec.kind == "bool":
                values[spec.name] = end == "high"
                continue
            v = spec.low if end == "low" else spec.high
            if spec.kind == "int":
                v = int(v)
            values[spec.name] = (float(v),) * VECTOR_LENGTH[spec.kind] if spec.kind in VECTOR_LENGTH else v
        b = box_body(size=(0.4, 0.2, 0.2), n_clusters=6, radius=0.15, velocity=(0.0, -1.0, 0.0))
        sim = make_sim(SceneSpec(f"params_{end}", [b], planes=[ground(-0.3)]), device, **values)
        return Setup(sim, initial_terms(sim),
                     notes=f"all {len(values)} numeric and boolean parameters at their {end} end "
                           f"(dt {values['solver.dt']}, substeps {values['solver.substeps']}, "
                           f"iterations {values['solver.constraint_iterations']}, gravity {values['solver.gravity'][0]:g} per axis)")
    return build


CASES: list[Case] = [
    Case("coplanar_clusters", "coplanar particles and clusters", _coplanar, 300),
    Case("collinear_clusters", "collinear particles and clusters", _collinear, 300),
    Case("one_to_three_members", "clusters of 1, 2 and 3 members", _tiny_clusters, 300),
    Case("mirrored_rest_shape", "start mirrored: every cluster inverted", _mirrored, 400),
    Case("coincident_particles", "30 particles at the same point", _coincident, 300),
    Case("collapsed_to_point", "all particles start at one point", _collapsed, 300),
    Case("large_dt_stiffness_1", "dt = 0.05 s at stiffness 1", _large_dt, 400),
    Case("impulse_1e3", "a 1e3 m/s impulse", _impulse, 200, observed_peak=1.08e4),
    Case("shatter_toughness_0", "toughness 0: shatter, buffers exhausted", _shatter, 200,
         expect_warning="fracture buffers"),
    Case("planes_closing_zero_gap", "two planes closing on a body to zero gap", _planes_closing, 120, observed_peak=2.43),
    Case("twist_ten_turns", "ten full turns of twist", _twist, 600, observed_peak=7.7),
    Case("elastic_1e5_steps", "1e5 elastic steps (pytest: 1e4)", _long_elastic, 100_000, test_steps=10_000,
         check_every=10),
    # (issue 21: the pieces break further under the new contacts and reach the fracture
    # buffers' cap within the 200 steps; peak kinetic energy 22.8 J, was 9.14 J)
    Case("params_every_step", "parameters changed every step while fracturing", _params_every_step, 200,
         allow_warning="fracture buffers", observed_peak=22.8),
    Case("dt_flip_60_600_hz", "dt 1/60 <-> 1/600 s every step", _dt_flip((1 / 60, 1 / 600)), 800),
    Case("dt_flip_1e-4_0.05_s", "dt 1e-4 <-> 0.05 s every step", _dt_flip((1e-4, 0.05)), 400),
    Case("enormous_projectile", "an enormous projectile (r = 10 m)", _enormous_projectile, 120),
    Case("many_projectiles", "40 projectiles at once", _many_projectiles, 120, observed_peak=29.8),
    Case("inside_plane", "a body starting inside the ground plane", _inside_plane, 200),
    Case("ground_impact_100", "100 m/s into the ground", _ground_impact, 120, observed_peak=13.7),
    Case("initial_stretch", "initial stretch (3, 0.3, 1)", _stretched, 300),
    Case("overrelaxed_stiffness_2", "stiffness 2, no damping, no strain limit", _overrelaxed, 300),
    Case("plastic_softening", "yield 0, flow rate 100, hardening -10", _plastic, 300, observed_peak=6.36),
    Case("spin_fracture", "30 rad/s spin while fracturing", _spin_fracture, 200, allow_warning="fracture buffers"),
    Case("fractured_contacts_1e5", "pieces colliding in a closed box, 1e5 steps (pytest: 1e4)", _fractured_in_a_box,
         100_000, test_steps=10_000, check_every=100, allow_warning="fracture buffers", observed_peak=0.644),
    Case("tiny_body", "a body 0.1 mm across", _tiny_body, 300),
    Case("huge_body", "a body 100 m across at 1 km", _huge_body, 200),
    Case("params_low_end", "every parameter at the low end of its range", _param_ends("low"), 60),
    Case("params_high_end", "every parameter at the high end of its range", _param_ends("high"), 30),
]
CASE_BY_NAME = {c.name: c for c in CASES}


def run_case(name: str, device: str = "cpu", steps: int | None = None) -> dict:
    """Run one case; the dict says whether the state stayed finite and the energy bounded.

    Keys: name, description, steps, particles, clusters, finite, first_nonfinite_step,
    max_kinetic_energy [J], energy_bound [J] (at the step of the largest KE / bound ratio),
    energy_ratio, energy_ok, checks_ok, check_notes, expected_warning_seen, warnings, error,
    wall_s, ms_per_step, notes, passed.
    """
    case = CASE_BY_NAME[name]
    steps = case.steps if steps is None else int(steps)
    out = {"name": name, "description": case.description, "device": device, "steps": steps,
           "finite": True, "first_nonfinite_step": None, "max_kinetic_energy": 0.0, "energy_bound": None,
           "energy_ratio": 0.0, "error": None, "warnings": [], "check_notes": [], "notes": ""}
    start = time.perf_counter()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            setup = case.build(device, steps)
            sim = setup.sim
            out["notes"] = setup.notes
            out["particles"] = sim.particle_count
            mass = float(host_masses(sim).sum())
            gravity = np.asarray(sim.params.solver_gravity, np.float64)
            out["energy_terms"] = {k: float(v) for k, v in setup.energy.items()}
            for k in range(steps):
                if setup.per_step is not None:
                    setup.per_step(sim, k)
                sim.step()
                if (k + 1) % case.check_every and k + 1 != steps:
                    continue
                x, v = sim.positions(), sim.velocities()
                if not (np.isfinite(x).all() and np.isfinite(v).all()):
                    out["finite"], out["first_nonfinite_step"] = False, k + 1
                    break
                gravity = np.asarray(sim.params.solver_gravity, np.float64)
                ke = kinetic_energy(sim)
                bound = energy_bound(setup, mass, gravity, sim.time)
                ratio = ke / bound if bound > 0 else (0.0 if ke == 0 else math.inf)
                out["max_kinetic_energy"] = max(out["max_kinetic_energy"], ke)
                if ratio >= out["energy_ratio"] or out["energy_bound"] is None:
                    out["energy_ratio"], out["energy_bound"], out["ratio_step"] = ratio, bound, k + 1
            out["clusters"] = sim.cluster_count
            out["particles_end"] = sim.particle_count
            if setup.check is not None and out["finite"]:
                out["check_notes"] = list(setup.check(sim))
        except Exception as exc:  # noqa: BLE001 - reported in the table and failed by the test
            out["error"] = f"{type(exc).__name__}: {exc}"
    out["wall_s"] = time.perf_counter() - start
    out["ms_per_step"] = 1e3 * out["wall_s"] / max(steps, 1)
    seen = sorted({f"{w.category.__name__}: {str(w.message)[:120]}" for w in caught
                   if issubclass(w.category, (RuntimeWarning, UserWarning))})
    out["warnings"] = seen
    out["expected_warning_seen"] = (case.expect_warning is None
                                    or any(case.expect_warning in w for w in seen))
    # any other RuntimeWarning (overflow, invalid value, ...) is a numerical problem
    allowed = [m for m in (case.expect_warning, case.allow_warning) if m]
    out["unexpected_warnings"] = [w for w in seen if w.startswith("RuntimeWarning")
                                  and not any(m in w for m in allowed)]
    out["known_bug"] = case.known_bug
    out["peak_bound"] = None if case.observed_peak is None else PEAK_MARGIN * case.observed_peak
    out["energy_ok"] = out["finite"] and out["energy_ratio"] <= 1.0 and (
        out["peak_bound"] is None or out["max_kinetic_energy"] <= out["peak_bound"])
    out["checks_ok"] = not out["check_notes"]
    out["passed"] = bool(out["error"] is None and out["finite"] and out["energy_ok"] and out["checks_ok"]
                         and out["expected_warning_seen"] and not out["unexpected_warnings"])
    return out


# -------------------------------------------------------------------------------------------------
# command line


COLUMNS = ("case", "steps", "particles", "finite", "max KE [J]", "bound [J]", "KE/bound", "ms/step", "result")


def _row(r: dict) -> list:
    result = "ok" if r["passed"] else "FAIL: " + "; ".join(
        [r["error"]] if r["error"] else
        ([f"non-finite at step {r['first_nonfinite_step']}"] if not r["finite"] else []) +
        (["energy above bound"] if r["finite"] and not r["energy_ok"] else []) + r["check_notes"] +
        ([] if r["expected_warning_seen"] else ["expected warning missing"]) +
        [f"unexpected {w[:60]}" for w in r["unexpected_warnings"]]) + (" (known bug)" if r["known_bug"] else "")
    return [r["name"], r["steps"], r.get("particles", "-"), "yes" if r["finite"] else "NO",
            f"{r['max_kinetic_energy']:.3g}", f"{r['energy_bound']:.3g}" if r["energy_bound"] else "-",
            f"{r['energy_ratio']:.2e}", f"{r['ms_per_step']:.2f}", result]


def markdown_table(results: list[dict]) -> str:
    lines = ["| " + " | ".join(COLUMNS) + " | notes |", "|" + "---|" * (len(COLUMNS) + 1)]
    for r in results:
        notes = r["notes"] + ("; warnings: " + ", ".join(w.split(":")[0] + ": " + w.split(": ", 1)[1][:60]
                                                          for w in r["warnings"]) if r["warnings"] else "")
        lines.append("| " + " | ".join(str(c) for c in _row(r)) + f" | {notes} |")
    return "\n".join(lines)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--case", action="append", choices=[c.name for c in CASES],
                        help="run only this case (repeatable); default: all")
    parser.add_argument("--device", default="cpu", help="Warp device (cpu, cuda:0)")
    parser.add_argument("--steps", type=int, default=None, help="steps of every case (default: each case's own)")
    parser.add_argument("--json", default=None, help="write the results as JSON to this path")
    parser.add_argument("--markdown", default=None, help="write the results as a Markdown table to this path")


def main(args) -> int:
    from .provenance import run_header
    from .report import emit, table

    names = args.case or [c.name for c in CASES]
    results = []
    for name in names:
        r = run_case(name, device=args.device, steps=args.steps)
        results.append(r)
        print(f"# {name}: {'ok' if r['passed'] else 'FAIL'} ({r['wall_s']:.1f} s)", flush=True)
    header = run_header(None, [args.device])
    text = table(COLUMNS, [_row(r) for r in results])
    failed = [r["name"] for r in results if not r["passed"]]
    text += f"\n{len(results) - len(failed)}/{len(results)} cases passed (safety factor {SAFETY:g})"
    emit(header, text, {"safety_factor": SAFETY, "cases": results}, args.json)
    if args.markdown:
        from pathlib import Path

        Path(args.markdown).write_text(markdown_table(results) + "\n", encoding="utf-8")
        print(f"# wrote {args.markdown}")
    return 1 if failed else 0
