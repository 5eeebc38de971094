"""Contacts that hold (`kernels/collision.py`): a stack of bodies stays at rest, a soft ball
rests on a slab without sinking into it, a fast head-on impact stops at the surface, and the
broad phase plus speculative reach find every pair a brute-force search over all particle
pairs finds.

Bodies are built as the bundled scenes build theirs (a YAML-style scene document: sampled
shapes, fuzzy clustering), small enough for the CPU.
"""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from csm_ros.scenes.yaml_scene import scene_from_dict
from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.contact import collisions, particle_grid
from csm_ros.solver.contact.collisions import body_spacing
from csm_ros.solver.data.precision import SINGLE
from csm_ros.solver.kernels import collision as kernels
from csm_ros.solver.step.simulation import CONTACT_RADIUS_FACTOR
from factories import deep_inside

SPACING = 0.04  # [m], sampling spacing of the bodies
wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


def box_body(name, size, center, seed, velocity=(0.0, 0.0, 0.0)):
    return {"name": name, "shape": {"type": "box", "size": list(size)}, "spacing": SPACING, "seed": seed,
            "center": list(center), "mass": 0.1, "velocity": list(velocity),
            "clustering": {"n_clusters": 8, "neighbor_radius": 0.2, "kernel": "invsq", "algorithm": "fuzzy",
                           "seed": 0}}


def scene(bodies, substeps, gravity, planes=(), device="cpu", **params):
    doc = {"name": "contacts", "bodies": bodies, "planes": list(planes),
           "params": {**params, "solver.device": device, "solver.dt": 1.0 / 60.0, "solver.substeps": substeps,
                      "material.rate_step": 1.0 / 60.0 / substeps, "solver.gravity": list(gravity),
                      "material.stiffness": 1.0, "material.damping": 0.3, "solver.constraint_iterations": 4,
                      "contact.friction": 0.6, "contact.restitution": 0.0}}
    return scene_from_dict(doc, "contacts.yaml")


def body_slices(sim):
    sizes = np.cumsum([0] + [len(b.positions) for b in sim.scene.bodies])
    return [slice(a, b) for a, b in zip(sizes[:-1], sizes[1:])]


def test_five_bodies_stacked_at_rest_stay_put():
    """Five boxes (320 particles each) stacked on the ground, each resting at the contact
    distance on the one below, for 30 s. Before the contact rewrite the stack collapsed or slid
    apart within seconds (kinetic energy up to 0.19 of m g h). Now: after the first second, in
    which the soft boxes sag under the weight above them (an elastic transient, ~1.5e-3 m g h
    at its peak), the kinetic energy stays below 1e-3 of m g h (h: the stack's height); no
    particle goes through the ground, none lies deeper than a spacing in another body, no body
    sinks by more than a spacing after the first second, and none moves sideways by more than a
    quarter of its width (measured: the top box creeps by up to ~5 cm over the 30 s, the
    sideways part of the pushes between its bumpy particle surface and the one below that
    friction does not hold; a box that slides off moves by more than half its width)."""
    size = (0.32, 0.2, 0.32)
    sc = scene([box_body(f"box{i}", size, (0.0, 0.1 + 0.3 * i, 0.0), seed=i) for i in range(5)], substeps=3,
               gravity=(0.0, -9.81, 0.0), planes=[{"name": "ground", "normal": [0, 1, 0], "offset": 0.0}])
    top = sc.bodies[0].positions[:, 1].max()
    for b in sc.bodies[1:]:  # at rest on the body below: exactly the contact distance apart
        gap = 2.0 * CONTACT_RADIUS_FACTOR * body_spacing(b.positions)
        b.positions[:, 1] += top + gap - b.positions[:, 1].min()
        top = b.positions[:, 1].max()
    sim = Simulation(sc, scene_params(sc))
    assert sim.solver.pipeline.collisions
    parts = body_slices(sim)
    n = sim.particle_count
    mass = sim.state.topology.particle_mass.numpy()[:n].astype(np.float64)
    x0 = sim.positions().astype(np.float64)
    mgh = mass.sum() * 9.81 * (x0[:, 1].max() - x0[:, 1].min())
    settled_at, worst = 60, 0.0
    for step in range(1800):
        sim.step()
        v = sim.velocities().astype(np.float64)
        if step + 1 >= settled_at:
            worst = max(worst, 0.5 * float((mass * (v * v).sum(1)).sum()) / mgh)
        if step + 1 == settled_at:
            heights = [sim.positions()[s, 1].mean() for s in parts]
        if step % 300 == 299 or step == 1799:
            x = sim.positions().astype(np.float64)
            assert x[:, 1].min() >= -1e-4, "a particle went through the ground"
            for lower, upper in zip(parts[:-1], parts[1:]):
                assert deep_inside(x[upper], x[lower], SPACING) == 0 and deep_inside(x[lower], x[upper], SPACING) == 0
    assert worst < 1e-3, f"kinetic energy reached {worst:.2e} of m g h after the first second"
    x = sim.positions().astype(np.float64)
    for s, h in zip(parts, heights):
        assert abs(x[s, 1].mean() - h) < SPACING, "a body sank (or rose)"
        assert np.abs(x[s][:, [0, 2]].mean(0) - x0[s][:, [0, 2]].mean(0)).max() < 0.25 * size[0], "a body slid"
    assert all(x[b, 1].mean() > x[a, 1].mean() + 0.8 * size[1] for a, b in zip(parts[:-1], parts[1:]))


def soft_ball(name, radius, center, seed):
    """A soft elastic ball as the bundled pile's (stiffness 0.15, 12 fuzzy clusters)."""
    return {"name": name, "shape": {"type": "sphere", "radius": radius}, "spacing": SPACING, "seed": seed,
            "center": list(center), "mass": 0.1,
            "clustering": {"n_clusters": 12, "neighbor_radius": 0.15, "kernel": "invsq", "algorithm": "fuzzy",
                           "seed": 0},
            "material": {"material.stiffness": 0.15, "material.damping": 0.2, "material.max_stretch": 0.3}}


@pytest.mark.parametrize("device", DEVICES)
def test_a_soft_ball_resting_on_a_slab_and_on_the_ground_stays_outside_them(device):
    """A soft ball (0.25 m, ~1000 particles) at rest at the contact distance on a stiff slab
    (0.8 x 0.16 x 0.8 m) that lies on the ground, and a second one on the ground beside it, for
    10 s. Before resting contacts projected deep particles out (`collisions.REST_DEPTH`), the
    ball on the slab sank into it: from the third second on 3-5 % of its particles lay deeper
    than a spacing in the slab (and 1 % of the slab's in it), its centre 0.56-0.62 of its
    radius above the slab's top. Now, checked every second: at most 1 % of either body lies
    deeper than a spacing in the other (measured: none), no particle goes through the ground,
    and the ball stays on the slab, its centre more than 0.8 of its radius above the slab's
    top (measured: 0.87 to 0.95)."""
    radius, thickness = 0.25, 0.16
    slab = box_body("slab", (0.8, thickness, 0.8), (0.0, 0.5 * thickness, 0.0), seed=0)
    sc = scene([slab, soft_ball("on_slab", radius, (0.0, 0.5, 0.0), 1),
                soft_ball("on_ground", radius, (0.75, 0.5, 0.0), 2)], substeps=3, gravity=(0.0, -9.81, 0.0),
               planes=[{"name": "ground", "normal": [0, 1, 0], "offset": 0.0}])
    gap = 2.0 * CONTACT_RADIUS_FACTOR * SPACING
    top = sc.bodies[0].positions[:, 1].max()
    lifts = [top + gap, 0.5 * SPACING]  # on the slab at the contact distance; on the ground
    for b, floor in zip(sc.bodies[1:], lifts):
        b.positions[:, 1] += floor - b.positions[:, 1].min()
    sim = Simulation(sc, scene_params(sc, overrides={"solver.device": device}))
    slab_part, on_slab, on_ground = body_slices(sim)
    for second in range(10):
        for _ in range(60):
            sim.step()
        x = sim.positions().astype(np.float64)
        assert x[:, 1].min() >= -1e-4, f"a particle went through the ground by {second + 1} s"
        sunk = deep_inside(x[on_slab], x[slab_part], SPACING)
        lifted = deep_inside(x[slab_part], x[on_slab], SPACING)
        assert sunk <= 0.01 * (on_slab.stop - on_slab.start), f"{sunk} particles of the ball lie deep in the slab at {second + 1} s"
        assert lifted <= 0.01 * (slab_part.stop - slab_part.start), f"{lifted} slab particles lie deep in the ball at {second + 1} s"
        height = x[on_slab, 1].mean() - x[slab_part, 1].max()
        assert height > 0.8 * radius, f"the ball's centre is {height:.3f} m above the slab's top at {second + 1} s"
    assert x[on_ground, 1].mean() > 0.4 * radius, "the ball on the ground lost its shape"


@pytest.mark.parametrize("substeps", [1, 4])
def test_head_on_impact_at_10_m_s_each_stops_at_the_surface(substeps):
    """Two 0.24 m boxes meet head-on at 10 m/s each (0.33 m of relative motion per step with one
    substep, more than a box is long). Before the rewrite they interpenetrated by about five
    particle spacings (three with 4 substeps). Speculative contacts stop them at the surface:
    no particle of either box ever gets more than a spacing past the other's front, none lies
    deeper than a spacing in the other; they did meet, and the total momentum stays zero."""
    size = (0.24, 0.24, 0.24)
    sc = scene([box_body("a", size, (-0.45, 0.0, 0.0), 0, (10.0, 0.0, 0.0)),
                box_body("b", size, (0.45, 0.0, 0.0), 1, (-10.0, 0.0, 0.0))], substeps=substeps, gravity=(0, 0, 0))
    sim = Simulation(sc, scene_params(sc))
    a, b = body_slices(sim)
    n = sim.particle_count
    mass = sim.state.topology.particle_mass.numpy()[:n].astype(np.float64)
    spacing = body_spacing(sc.bodies[0].positions)
    reach, closest = -np.inf, np.inf
    for _ in range(40):
        sim.step()
        x = sim.positions().astype(np.float64)
        reach = max(reach, x[a, 0].max() - x[b, 0].min())  # > 0: a's front past b's
        closest = min(closest, x[b, 0].min() - x[a, 0].max())
        assert deep_inside(x[a], x[b], spacing) == 0 and deep_inside(x[b], x[a], spacing) == 0
    assert reach < spacing, f"penetration {reach / spacing:.2f} spacings"
    assert closest < 2.0 * spacing, "the boxes never met"
    v = sim.velocities().astype(np.float64)
    assert np.abs((mass[:, None] * v).sum(0)).max() <= 1e-4 * float((mass * 10.0).sum())
    assert np.abs(v[:, 0]).max() < 5.0  # stopped, not passed through each other


def brute_force_pairs(x, v, radius, rest, fragment, body, h, margin, near, tol):
    """Pairs (i < j) the contact passes must find, by the rules of `collide_particles`, in
    float64 over all pairs: (robust, borderline) boolean matrices [n, n]; borderline pairs lie
    within `tol` [m] of a threshold, where float32 may decide either way."""
    d = x[:, None, :] - x[None, :, :]
    dist = np.linalg.norm(d, axis=2)
    np.fill_diagonal(dist, np.inf)
    dmin = radius[:, None] + radius[None, :]
    rest_dist = np.linalg.norm(rest[:, None, :] - rest[None, :, :], axis=2)
    same_body = body[:, None] == body[None, :]
    same_piece = fragment[:, None] == fragment[None, :]
    pair_dmin = np.where(same_body & ~same_piece, np.minimum(collisions.PIECE_CONTACT_SCALE * dmin, rest_dist), dmin)
    n = d / dist[..., None]
    closing = np.maximum(-((v[:, None, :] - v[None, :, :]) * n).sum(-1), 0.0)
    allowed = np.where(same_body, 0.0, np.minimum(h * closing, margin))  # (pieces of one body only touch)
    value = allowed - (dist - pair_dmin)  # > 0: a contact (touching or speculative)
    rule = np.ones_like(value)  # > 0: the pair rules allow it
    rule = np.where(same_body & same_piece, rest_dist - collisions.SELF_CONTACT_REST_GAP * dmin, rule)
    rule = np.where(same_body & ~same_piece, rest_dist - kernels.CLONE_GAP * dmin, rule)
    both = near[:, None] & near[None, :]
    needs_near = same_body & same_piece  # same-fragment pairs count only where both take part
    ok = (~needs_near) | both
    robust = (value > tol) & (rule > tol) & ok
    border = (np.abs(value) <= tol) | (np.abs(rule) <= tol)
    return robust, border & ok


def check_against_brute_force(sim, min_pairs):
    """Run one collision stage on the current state and compare its pairs with brute force:
    (i, j) of the robust pairs, the particles' fragments and bodies, and which particles have a
    borderline pair (bool [n])."""
    n = sim.particle_count
    topo = sim.state.topology
    body = topo.particle_body.numpy()[:n]
    fragment = sim.state.particle_fragment.numpy()[:n]
    h = sim.params.solver_dt / sim.params.solver_substeps
    stage = sim.solver.collisions
    x, v = sim.positions().astype(np.float64), sim.velocities().astype(np.float64)
    stage.run(sim.solver, sim.state)
    near = stage.particle_near.numpy()[:n] > 0
    weight = stage.contact_weight.numpy()[:n]
    reach = stage._reach.numpy()[:n].astype(np.float64)
    max_radius = float(sim.model.max_particle_radius)
    margin = collisions.SPECULATIVE_REACH * 2.0 * max_radius
    robust, border = brute_force_pairs(x, v, topo.particle_radius.numpy()[:n].astype(np.float64),
                                       topo.rest_positions.numpy()[:n].astype(np.float64), fragment, body, h,
                                       margin, near, tol=1e-5)
    i, j = np.nonzero(robust)
    assert len(i) > min_pairs, "the layout has too few contacts to test anything"
    other = fragment[i] != fragment[j]
    assert near[i[other]].all(), "the broad phase missed a particle of a pair of pieces"
    dist = np.linalg.norm(x[i] - x[j], axis=1)
    assert (dist < reach[i] - 1e-6).all(), "a pair lies beyond the search reach of one of its particles"
    expected = np.zeros(n, bool)
    expected[i] = True
    possible = expected | border.any(axis=1)
    found = near & (weight > 0)
    assert (found | ~expected).all(), f"{int((expected & ~found).sum())} particles' contacts missed"
    assert (possible | ~found).all(), f"{int((found & ~possible).sum())} particles with contacts brute force has not"
    return i, j, fragment, body, border.any(axis=1)


def set_state(sim, fragment=None, velocity=None, squeeze=None):
    n, cap = sim.particle_count, sim.model.particle_capacity
    if fragment is not None:
        f = sim.state.particle_fragment.numpy()
        f[:n] = fragment
        sim.state.particle_fragment.assign(f)
    if velocity is not None:
        v = np.zeros((cap, 3), np.float32)
        v[:n] = velocity
        sim.state.particle_qd.assign(v)
    if squeeze is not None:
        q = sim.state.particle_q.numpy()
        for s in body_slices(sim):  # squeezed (not its rest shape): its pieces press on each other
            q[s] = q[s].mean(0) + squeeze * (q[s] - q[s].mean(0))
        sim.state.particle_q.assign(q)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_broad_phase_finds_every_pair_brute_force_finds(seed, device):
    """Random layouts of three boxes near and into each other, each squeezed by 10 % and cut in
    two fragments by a random plane, with random velocities per fragment (up to 4 m/s, so
    several speed classes): every pair a brute-force search finds (touching or speculative,
    between bodies or pieces of one body) has both particles flagged and within both their
    search reaches, and the contact pass counts contacts for exactly the particles of such
    pairs (pairs within 1e-5 m of a threshold may go either way)."""
    rng = np.random.default_rng(seed)
    bodies = [box_body(f"b{k}", (0.2, 0.2, 0.2), rng.uniform(-0.15, 0.15, 3), seed=10 * seed + k) for k in range(3)]
    sc = scene(bodies, substeps=1, gravity=(0, 0, 0), device=device)
    sim = Simulation(sc, scene_params(sc))
    n = sim.particle_count
    x = sim.positions().astype(np.float64)
    fragment = np.empty(n, np.int32)
    velocity = np.empty((n, 3), np.float32)
    for k, s in enumerate(body_slices(sim)):
        side = ((x[s] - x[s].mean(0)) @ rng.normal(size=3) > 0).astype(np.int32)
        fragment[s] = 2 * k + side
        for f in (0, 1):
            velocity[s][side == f] = rng.uniform(-4.0, 4.0, 3)
    velocity += rng.normal(0.0, 0.2, velocity.shape).astype(np.float32)
    set_state(sim, fragment, velocity, squeeze=0.9)
    i, j, fragment, body, _ = check_against_brute_force(sim, min_pairs=50)
    assert np.unique(fragment[i]).size >= 4 and (body[i] != body[j]).any() and (body[i] == body[j]).any()


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_one_body_flags_exactly_the_particles_of_piece_contacts(seed, device):
    """One box cut in three fragments by two random planes, the fragments pushed half a spacing
    into each other and the positions jittered: the broad phase of a scene of one body flags
    every particle of a pair of pieces brute force finds, and no other (pairs within 1e-5 m of
    a threshold may go either way), so the contact pass runs along the pressing crack faces,
    not along every crack."""
    rng = np.random.default_rng(seed)
    sc = scene([box_body("box", (0.32, 0.24, 0.24), (0.0, 0.0, 0.0), seed)], substeps=1, gravity=(0, 0, 0),
               device=device, **{"fracture.enabled": True, "fracture.toughness": 1.0e6})  # (one body: contacts with fracture)
    sim = Simulation(sc, scene_params(sc))
    x = sim.positions().astype(np.float64)
    fragment = np.zeros(len(x), np.int32)
    q = sim.state.particle_q.numpy()
    n = len(x)
    for cut in (1, 2):
        normal = rng.normal(size=3)
        normal /= np.linalg.norm(normal)
        side = (x - x.mean(0)) @ normal > rng.uniform(-0.04, 0.04)
        fragment[side] += cut
        q[:n][side] -= 0.5 * SPACING * normal  # (into the rest: its crack faces press)
    q[:n] += rng.normal(0.0, 0.05 * SPACING, (n, 3))
    sim.state.particle_q.assign(q)
    set_state(sim, fragment, np.zeros((n, 3), np.float32))
    i, j, fragment, body, borderline = check_against_brute_force(sim, min_pairs=30)
    assert (fragment[i] != fragment[j]).all() and np.unique(fragment).size >= 3
    near = sim.solver.collisions.particle_near.numpy()[:n] > 0
    stage = sim.solver.collisions
    partners = np.zeros(n, bool)
    partners[i] = partners[j] = True
    assert near[partners].all()
    assert (partners | borderline | ~near).all(), \
        f"{int((near & ~partners & ~borderline).sum())} particles flagged without a piece contact"
    assert near.sum() < 0.5 * n, "the broad phase flagged most of the body"
    assert stage.near_any.numpy()[0] == 1


@pytest.mark.parametrize("device", DEVICES)
def test_a_body_folded_onto_itself_keeps_its_self_contacts(device):
    """A bar cut in three slabs, the outer two one fragment, its right end moved onto the left
    slab beside the middle one: pairs of one fragment far apart at rest now overlap (a body
    folded onto itself), next to another fragment, so the broad phase flags them. The contact
    pass, which rejects its own fragment's candidates near at rest early and skips whole cells
    of them (`rest_near`), finds every pair brute force finds, these self-contacts among
    them."""
    sc = scene([box_body("bar", (0.4, 0.1, 0.1), (0.0, 0.0, 0.0), 0),
                box_body("far", (0.08, 0.08, 0.08), (0.0, 1.0, 0.0), 1)], substeps=1, gravity=(0, 0, 0), device=device)
    sim = Simulation(sc, scene_params(sc))
    x = sim.positions().astype(np.float64)
    bar, far = body_slices(sim)
    fragment = np.where(np.abs(x[:, 0]) < 0.05, 1, 0).astype(np.int32)
    fragment[far] = 2
    set_state(sim, fragment, np.zeros_like(x, dtype=np.float32))
    q = sim.state.particle_q.numpy()
    right = np.flatnonzero((x[:, 0] > 0.13) & (np.arange(len(x)) < bar.stop))
    q[right, 0] -= 0.25 - 0.3 * SPACING  # (onto the left slab, between its particles)
    sim.state.particle_q.assign(q)
    i, j, fragment, body, _ = check_against_brute_force(sim, min_pairs=20)
    folded = (fragment[i] == fragment[j]) & (np.isin(i, right) != np.isin(j, right))
    assert folded.sum() >= 10, "the layout has too few self-contacts to test them"


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("seed", [0, 1])
def test_one_body_contact_pass_counts_every_pair_brute_force_finds(seed, device):
    """A single bar (no other body: the pair rules of one body alone) cut in three slabs, the
    outer two one fragment, its right end folded onto the left slab beside the middle one and
    the positions jittered: pairs of one fragment far apart at rest overlap (self-contacts)
    next to pairs of two fragments. The contact pass looks into a cell only as far as the
    pairs there can touch (other fragments within `PIECE_CONTACT_SCALE` of the contact
    distance, its own fragment only where far apart at rest); every pair of one body weighs 1
    in the count, so each flagged particle's count is the number of its pairs brute force
    finds (pairs within 1e-5 m of a threshold may go either way)."""
    rng = np.random.default_rng(seed)
    sc = scene([box_body("bar", (0.48, 0.2, 0.2), (0.0, 0.0, 0.0), seed)], substeps=1, gravity=(0, 0, 0),
               device=device, **{"fracture.enabled": True, "fracture.toughness": 1.0e6})
    sim = Simulation(sc, scene_params(sc))
    assert len(sim.model.body_radius) == 1
    n = sim.particle_count
    x = sim.positions().astype(np.float64)
    fragment = np.where(np.abs(x[:, 0] - rng.uniform(-0.01, 0.01)) < 0.05, 1, 0).astype(np.int32)
    set_state(sim, fragment, np.zeros((n, 3), np.float32))
    q = sim.state.particle_q.numpy()
    right = np.flatnonzero(x[:, 0] > 0.13)
    q[right, 0] -= 0.25 - 0.3 * SPACING  # (onto the left slab, between its particles)
    q[:n] += rng.normal(0.0, 0.05 * SPACING, (n, 3))
    sim.state.particle_q.assign(q)
    x = sim.positions().astype(np.float64)  # (before the pass moves them)
    i, j, fragment, body, _ = check_against_brute_force(sim, min_pairs=20)
    stage = sim.solver.collisions
    near = stage.particle_near.numpy()[:n] > 0
    count = stage.contact_weight.numpy()[:n]
    topo = sim.state.topology
    robust, border = brute_force_pairs(x, np.zeros((n, 3)),
                                       topo.particle_radius.numpy()[:n].astype(np.float64),
                                       topo.rest_positions.numpy()[:n].astype(np.float64), fragment, body, 1.0,
                                       0.0, near, tol=1e-5)
    robust, border = robust & near[:, None] & near[None, :], border & near[:, None] & near[None, :]
    least, most = robust.sum(axis=1), (robust | border).sum(axis=1)
    assert ((count[near] >= least[near]) & (count[near] <= most[near])).all(), \
        f"{int(((count < least) | (count > most))[near].sum())} flagged particles counted other pairs than brute force"
    folded = (fragment[i] == fragment[j]) & (np.isin(i, right) != np.isin(j, right))
    assert folded.sum() >= 10 and (fragment[i] != fragment[j]).sum() >= 10, "the layout tests too few pairs"


def test_a_fast_small_body_marks_the_slow_particles_it_can_reach():
    """A small box flies at 8 m/s at a large one at rest, 0.12 m away: the large box's particles
    are slow (the mean velocity is nearly theirs), their own reach does not get to the small
    box; the fast particles mark them, and brute force agrees on every speculative pair."""
    sc = scene([box_body("slab", (0.48, 0.2, 0.48), (0.0, 0.0, 0.0), 0),
                box_body("pebble", (0.08, 0.08, 0.08), (0.0, 0.1 + 0.12 + 0.04, 0.0), 1)], substeps=1,
               gravity=(0, 0, 0))
    sim = Simulation(sc, scene_params(sc))
    slab, pebble = body_slices(sim)
    x = sim.positions()
    assert x[pebble, 1].min() - x[slab, 1].max() > 0.1
    velocity = np.zeros((sim.particle_count, 3), np.float32)
    velocity[pebble, 1] = -8.0
    set_state(sim, velocity=velocity)
    i, j, fragment, body, _ = check_against_brute_force(sim, min_pairs=5)
    assert (body[i] != body[j]).all()
    assert sim.solver.collisions._marks.numpy()[:, slab].any(), "no slow particle was marked"




@pytest.mark.parametrize("extent, capacity", [((1.0, 0.5, 0.1), 10 ** 6), ((1.0, 0.5, 0.1), 10_000),
                                               ((0.0, 0.0, 0.0), 10), ((5.0, 5.0, 5.0), 10)])
def test_the_grid_spans_the_bounding_box_within_its_cells(extent, capacity):
    """Each build sizes the grid on the device: the bounding box plus the reach on each side
    per axis (at least `MIN_DIM`), centred on the box; beyond the allocated cells the axes
    shrink alike, never below `MIN_DIM`."""
    width, reach = 0.02, 3
    rng = np.random.default_rng(0)
    n = min(64, capacity)
    x = rng.random((n, 3)) * np.asarray(extent) + (0.3, -1.0, 2.0)
    x[:2] = np.asarray((0.3, -1.0, 2.0)) + np.array([[0.0, 0.0, 0.0], extent])  # (the box's corners)
    builder = particle_grid.ParticleGridBuilder(capacity, "cpu", reach=reach)
    q = np.zeros((capacity, 3), np.float32)
    q[:n] = x
    builder.build(wp.array(q, dtype=wp.vec3, device="cpu"), wp.array([n, 0, 0, 0], dtype=int, device="cpu"), width)
    dims = np.asarray(builder.dims)
    least = int(particle_grid.SINGLE.kernels("particle_grid").MIN_DIM)
    want = np.maximum(np.ceil(np.asarray(extent) / width - 1e-4) + 2 * reach + 1, least)
    assert (dims >= least).all() and np.prod(dims) <= builder.cells
    if np.prod(want) <= builder.cells:
        assert np.abs(dims - want).max() <= 1, (dims, want)
        lower = builder.grid.lower.numpy()[0]
        assert ((x[:n] - lower) / width >= reach - 1).all() and ((x[:n] - lower) / width <= dims - reach + 1).all()
    else:
        assert (dims < want).any() and np.prod(dims) > 0.5 * builder.cells


@pytest.mark.parametrize("seed", [3, 4])
def test_pieces_far_apart_flag_only_the_particles_near_another_piece(seed, monkeypatch):
    """Two boxes pressed into each other and a third cut in two, then moved two periods of a
    16-cell wrapped grid away along x (where a wrapped grid made every cell of the first two
    look mixed with the third's): the next build spans the wider box, brute force agrees on
    every pair, and a flagged particle has a particle of another piece within its largest
    reach plus a cell diagonal (the far side of every box takes no part)."""
    monkeypatch.setattr(particle_grid, "CELLS_PER_PARTICLE", 200)  # (a small scene: room for the wide layout)
    rng = np.random.default_rng(seed)
    centers = [(0.0, 0.0, 0.0), (0.17 + rng.uniform(0.0, 0.02), rng.uniform(-0.05, 0.05), 0.0), (0.6, 0.0, 0.0)]
    bodies = [box_body(f"b{k}", (0.2, 0.2, 0.2), c, seed=10 * seed + k) for k, c in enumerate(centers)]
    sc = scene(bodies, substeps=1, gravity=(0, 0, 0))
    sim = Simulation(sc, scene_params(sc))
    stage = sim.solver.collisions
    n = sim.particle_count
    x = sim.positions().astype(np.float64)
    slices = body_slices(sim)
    fragment = np.arange(n, dtype=np.int32) * 0
    for k, s in enumerate(slices):
        fragment[s] = 2 * k
    third = slices[2]
    fragment[third] += ((x[third] - x[third].mean(0)) @ rng.normal(size=3) > 0).astype(np.int32)
    set_state(sim, fragment, np.zeros((n, 3), np.float32))
    width = stage.cell_width()
    stage.run(sim.solver, sim.state)
    before = stage.grid.dims  # (the three boxes side by side)
    q = sim.state.particle_q.numpy()
    q[third] += (32 * width, 0.0, 0.0)  # (two periods of 16 cells)
    q[third] = q[third].mean(0) + 0.9 * (q[third] - q[third].mean(0))  # (its pieces press on each other)
    sim.state.particle_q.assign(q)
    i, j, fragment, body, _ = check_against_brute_force(sim, min_pairs=20)
    assert stage.grid.dims[0] >= before[0] + 32  # (the build followed the wider box)
    assert (body[i] != body[j]).any() and (fragment[i] // 2 == 2).any()
    near = stage.particle_near.numpy()[:n] > 0
    x = sim.positions().astype(np.float64)
    r = sim.state.topology.particle_radius.numpy()[:n].astype(np.float64)
    max_radius = float(sim.model.max_particle_radius)
    bound = r + max_radius + collisions.SPECULATIVE_REACH * 2.0 * max_radius + np.sqrt(3.0) * width
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    other = fragment[:, None] != fragment[None, :]
    has_other = (np.where(other, d, np.inf) < bound[:, None]).any(axis=1)
    assert near.any() and not (near & ~has_other).any(), f"{int((near & ~has_other).sum())} flagged far from any piece"
    assert (~near).sum() > n // 5, "the particles far from another piece must not take part"


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("per_slot", [False, True])
@pytest.mark.parametrize("seed, wrapped", [(5, False), (6, False), (7, True)])
def test_one_body_broad_phase_finds_every_pair_of_pieces(seed, wrapped, per_slot, device, monkeypatch):
    """A single body (the broad phase of pieces only, `compare_neighbour_cells` over the grid
    of the regions where fragments meet, one thread per occupied cell or per grid slot,
    `PIECE_PAIRS_PER_SLOT`) cut in three fragments by two random planes and squeezed
    by 10 %, so its pieces press on each other; with `wrapped`, one fragment moved 20 cell
    widths away in a grid of 16 cells a side (it wraps onto the others' cells). Brute force
    agrees on every pair, and (without wrapping) every flagged particle has a particle of
    another fragment within the cells its reach overlaps (the inside of each piece takes no
    part)."""
    if wrapped:
        monkeypatch.setattr(particle_grid, "CELLS_PER_PARTICLE", 1)  # (16**3 cells: the layout wraps)
    monkeypatch.setattr(collisions, "PIECE_PAIRS_PER_SLOT", per_slot)
    rng = np.random.default_rng(seed)
    sc = scene([box_body("block", (0.56, 0.4, 0.4), (0.0, 0.0, 0.0), seed)], substeps=1, gravity=(0, 0, 0),
               device=device)
    params = scene_params(sc, overrides={"fracture.enabled": True, "fracture.toughness": 1e6})
    sim = Simulation(sc, params)
    stage = sim.solver.collisions
    assert stage is not None and len(sim.model.body_radius) == 1
    n = sim.particle_count
    x = sim.positions().astype(np.float64)
    c = x.mean(0)
    fragment = ((x - c) @ rng.normal(size=3) > 0).astype(np.int32)
    fragment += 2 * ((x - c - rng.uniform(-0.05, 0.05, 3)) @ rng.normal(size=3) > 0).astype(np.int32)
    assert np.unique(fragment).size >= 3
    set_state(sim, fragment, np.zeros((n, 3), np.float32), squeeze=0.9)
    width = stage.cell_width()
    if wrapped:
        q = sim.state.particle_q.numpy()
        moved = np.flatnonzero(fragment == fragment.max())
        q[moved] += (20 * width, 0.0, 0.0)
        sim.state.particle_q.assign(q)
    i, j, fragment, body, _ = check_against_brute_force(sim, min_pairs=20)
    if wrapped:  # (wrapped cells mix far copies: more candidates, never a missed pair)
        assert stage.grid.dims[0] < 30  # (the grid could not span the box: it wrapped)
        return
    near = stage.particle_near.numpy()[:n] > 0
    x = sim.positions().astype(np.float64)
    r = sim.state.topology.particle_radius.numpy()[:n].astype(np.float64)
    # (a cell of another fragment overlaps the box of half-side r + max_radius around the
    # particle: that fragment's particle lies within the box widened by a cell per axis)
    bound = np.sqrt(3.0) * (r + float(sim.model.max_particle_radius) + width)
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    has_other = (np.where(fragment[:, None] != fragment[None, :], d, np.inf) < bound[:, None]).any(axis=1)
    assert near.any() and not (near & ~has_other).any(), f"{int((near & ~has_other).sum())} flagged far from any piece"
    assert (~near).sum() > n // 10, "the particles inside the pieces must not take part"


@pytest.mark.parametrize("device", DEVICES)
def test_one_body_grid_holds_the_particles_near_another_fragment(device):
    """A long bar cut in three fragments across its length, each end piece pushed a quarter of
    a spacing into the middle one: the grid of the broad phase (`fragment_regions`) holds every
    particle within a cell width of another fragment and leaves the far parts of the end
    pieces out, and the broad phase and the contact pass give, bit for bit, what a grid of
    every particle gives; fragments whose ids share a slot (ids f and f + capacity) are held
    whole, and so is everything where there are more fragments than `FRAGMENT_REGION_LIMIT`."""
    sc = scene([box_body("bar", (1.6, 0.16, 0.16), (0.0, 0.0, 0.0), 5)], substeps=1, gravity=(0, 0, 0),
               device=device, **{"fracture.enabled": True, "fracture.toughness": 1.0e6})
    sim = Simulation(sc, scene_params(sc))
    stage = sim.solver.collisions
    n, cap = sim.particle_count, sim.model.particle_capacity
    x = sim.positions().astype(np.float64)
    fragment = np.digitize(x[:, 0], [-0.4, 0.4]).astype(np.int32)
    q = sim.state.particle_q.numpy().copy()  # (the positions every run starts from)
    q[:n][fragment == 0, 0] += 0.25 * SPACING
    q[:n][fragment == 2, 0] -= 0.25 * SPACING
    sim.state.particle_q.assign(q)
    set_state(sim, fragment, np.zeros((n, 3), np.float32))
    width = stage.cell_width()

    def run(keep_on):
        stage._keep.on = keep_on
        sim.state.particle_q.assign(q)
        sim.state.particle_qd.zero_()
        stage.run(sim.solver, sim.state)
        return ([a.numpy()[:n].copy() for a in (stage.particle_near, stage.contact_weight, sim.state.particle_q,
                                                 sim.state.particle_qd)], stage.grid.grid.keys.numpy()[:n] >= 0)

    filtered, kept = run(1)
    full, kept_all = run(0)
    assert kept_all.all()
    for a, b in zip(filtered, full):
        assert (a == b).all()
    x = q[:n].astype(np.float64)
    d = np.linalg.norm(x[:, None] - x[None], axis=2)
    near_other = (np.where(fragment[:, None] != fragment[None, :], d, np.inf) < width).any(axis=1)
    assert near_other.any() and kept[near_other].all(), "a particle near another fragment is not in the grid"
    far = np.abs(x[:, 0]) > 0.6
    assert far.sum() > n // 5 and not kept[far].any() and filtered[0].sum() > 0
    shared = fragment.copy()
    shared[fragment == 2] = cap  # (the slot of fragment 0)
    set_state(sim, shared)
    _, kept = run(1)
    assert kept[fragment != 1].all()
    many = (np.arange(n) % (int(kernels.FRAGMENT_REGION_LIMIT) + 1)).astype(np.int32)
    set_state(sim, many)  # (more fragments than the limit: every particle)
    _, kept = run(1)
    assert kept.all()


def test_mixed_cells_are_the_cells_with_another_fragment_around():
    """`compare_neighbour_cells` in mode `CELLS_MIXED` (each occupied cell against its 13 forward
    neighbours, marking both) marks exactly the occupied cells whose 27 cells hold more than one
    fragment (a grid that does not wrap), from random fragment layouts with crowded and lone
    cells."""
    rng = np.random.default_rng(11)
    n, width = 3000, 0.05
    x = rng.uniform(-0.3, 0.3, size=(n, 3)).astype(np.float32)
    x[:600] = rng.uniform(0.0, 0.049, size=(600, 3))  # (one crowded cell region)
    fragment = (rng.random(n) < 0.02).astype(np.int32) * rng.integers(1, 5, n).astype(np.int32)
    fragment[x[:, 0] > 0.2] = 7  # (a block of one other fragment)
    body = np.zeros(n, np.int32)
    k = kernels
    builder = particle_grid.ParticleGridBuilder(n, "cpu", reach=1)
    active = wp.array([n, 0, 0], dtype=int, device="cpu")
    builder.build(wp.array(x, dtype=wp.vec3, device="cpu"), active, width)
    g = builder.grid
    cells = builder.cells
    ranges = collisions.cell_ranges(cells, "cpu", SINGLE)
    frag, bod = wp.array(fragment, dtype=int, device="cpu"), wp.array(body, dtype=int, device="cpu")
    rest, radius = wp.zeros(n, dtype=wp.vec3, device="cpu"), wp.zeros(n, dtype=float, device="cpu")
    wp.launch(k.cell_pieces, dim=n, inputs=[g.used, g, frag, bod, rest, radius, 1], outputs=[ranges], device="cpu")
    near, reach, near_any = (wp.zeros(n, dtype=int, device="cpu"), wp.zeros(n, dtype=float, device="cpu"),
                             wp.zeros(1, dtype=int, device="cpu"))
    wp.launch(k.compare_neighbour_cells, dim=n, inputs=[g.used, g, radius, frag, rest, 0.0, 1.0, k.CELLS_MIXED, 0],
              outputs=[ranges, near, reach, near_any], device="cpu")
    mixed = ranges.mixed
    dims = np.asarray(builder.dims)
    lower = g.lower.numpy()[0].astype(np.float64)
    cell = np.floor((x.astype(np.float64) - lower) / width).astype(np.int64)
    assert (cell >= 0).all() and (cell < dims).all()  # (no wrapping)
    occupied = {}
    for p, cc in enumerate(map(tuple, cell)):
        occupied.setdefault(cc, set()).add(int(fragment[p]))
    expected = {}
    for cc in occupied:
        around = set()
        for off in np.ndindex(3, 3, 3):
            around |= occupied.get(tuple(np.asarray(cc) + np.asarray(off) - 1), set())
        expected[cc] = len(around) > 1
    m = mixed.numpy()
    got = {cc: bool(m[(cc[0] * dims[1] + cc[1]) * dims[2] + cc[2]]) for cc in occupied}
    assert got == expected
    assert 0 < sum(expected.values()) < len(expected)
    assert int(g.used.numpy()[0]) == len(occupied)


def test_fragment_runs_give_the_boxes_of_fragment_boxes():
    """The CPU's fragment boxes in two passes (`fragment_runs` per chunk of particles, then
    `merge_fragment_runs`) equal those of `fragment_boxes` taking the particles one by one, bit
    for bit: boxes, id ranges, counts and the order of the used slots, with runs across chunk
    boundaries, two fragments in one slot, ids beyond the slots and tied coordinates (+0.0 and
    -0.0 among them, where the first of equal values is kept)."""
    rng = np.random.default_rng(3)
    n = 2000
    ids = np.repeat(rng.choice([0, 4, 7, 9, 4 + n, 13 + 3 * n, 21], 200), rng.integers(1, 40, 200))[:n]
    assert len(ids) == n and len(np.unique(ids % n)) < len(np.unique(ids))  # (a shared slot)
    x = np.round(rng.uniform(-0.3, 0.3, (n, 3)) / 0.05) * 0.05  # (many equal coordinates)
    x[ids == 9, 1] = np.abs(x[ids == 9, 1])  # (fragment 9's lowest y and fragment 7's highest z: zeros)
    x[ids == 7, 2] = -np.abs(x[ids == 7, 2])
    x[rng.random((n, 3)) < 0.1] = -0.0
    x[rng.random((n, 3)) < 0.1] = 0.0

    def boxes():
        b = kernels.FragmentBoxes()
        far = float(kernels.FAR)
        b.lower = wp.full(n, wp.vec3(far, far, far), dtype=wp.vec3, device="cpu")
        b.upper = wp.full(n, wp.vec3(-far, -far, -far), dtype=wp.vec3, device="cpu")
        b.first = wp.full(n, 2147483647, dtype=int, device="cpu")
        b.last = wp.full(n, -2147483647, dtype=int, device="cpu")
        b.count = wp.zeros(n, dtype=int, device="cpu")
        b.used = wp.zeros(n, dtype=int, device="cpu")
        b.used_count = wp.zeros(1, dtype=int, device="cpu")
        return b

    for live in (n, 1333):
        active = wp.array([live], dtype=int, device="cpu")
        xs = wp.array(x.astype(np.float32), dtype=wp.vec3, device="cpu")
        fragment = wp.array(ids.astype(np.int32), dtype=int, device="cpu")
        one, merged = boxes(), boxes()
        wp.launch(kernels.fragment_boxes, dim=n, inputs=[active, xs, fragment, one], device="cpu")
        runs = kernels.FragmentRuns()
        for name in ("slot", "first", "last", "count"):
            setattr(runs, name, wp.zeros(n, dtype=int, device="cpu"))
        runs.lower = wp.zeros(n, dtype=wp.vec3, device="cpu")
        runs.upper = wp.zeros(n, dtype=wp.vec3, device="cpu")
        runs.runs = wp.zeros(-(-n // int(kernels.BOX_CHUNK)), dtype=int, device="cpu")
        wp.launch(kernels.fragment_runs, dim=-(-n // int(kernels.BOX_CHUNK)), inputs=[active, xs, fragment, n, runs],
                  device="cpu")
        wp.launch(kernels.merge_fragment_runs, dim=1, inputs=[active, runs, merged], device="cpu")
        chunk = int(kernels.BOX_CHUNK)  # (a run ends where the slot changes or a chunk does)
        slots = ids[:live] % n
        want = [1 + int((np.diff(slots[k:k + chunk]) != 0).sum()) for k in range(0, live, chunk)]
        assert list(runs.runs.numpy()[:len(want)]) == want and 50 < sum(want) < live / 4
        used = int(one.used_count.numpy()[0])
        assert used == int(merged.used_count.numpy()[0]) == len(np.unique(ids[:live] % n))
        np.testing.assert_array_equal(merged.used.numpy()[:used], one.used.numpy()[:used])
        for name in ("lower", "upper", "first", "last", "count"):
            a, b = getattr(one, name).numpy(), getattr(merged, name).numpy()
            assert a.tobytes() == b.tobytes(), name  # (bit for bit: the sign of a zero too)
