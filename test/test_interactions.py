"""Interactions: grips (moving, twisting, tilting, constraint planes), barrier planes,
cylinders, projectiles, lifetimes, collisions between bodies and fragments."""

import math
import warnings

import numpy as np
import pytest
import warp as wp

from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.commands.control import CommandError
from csm_ros.solver.kernels.contact import plane_contacts, plane_sweep
from csm_ros.solver.kernels.tables import PlaneTable
from csm_ros.spec.scene import BodySpec, SceneSpec
from factories import box_scene, ground, lattice_box, range_clusters

wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])
DT = 1.0 / 60.0


def bar(device, interactions=(), **over):
    scene = box_scene(size=(1.0, 0.2, 0.2), spacing=0.05, n_clusters=8, seed=1)
    scene.interactions = list(interactions)
    params = {"solver.device": device, "solver.gravity": (0, 0, 0), "material.stiffness": 0.5, **over}
    return Simulation(scene, scene_params(scene, overrides=params))


def held(sim, normal, offset):
    rest = sim.state.topology.rest_positions.numpy()[: sim.particle_count]
    return rest @ np.asarray(normal, float) > offset


def test_restore_keeps_the_toughness_multipliers_and_a_grip_change_recomputes_them():
    """A restore, a device or precision switch builds a new solver; the multipliers it finds are
    the state's (inherited by split halves) and stay. Changing the grips recomputes them, and so
    does a reset."""
    sim = bar("cpu", [{"type": "moving_plane", "name": "grip", "normal": (1.0, 0, 0), "offset": 0.2,
                       "velocity": 0.0}], **{"fracture.enabled": True, "fracture.toughness": 0.5})
    sim.step()
    n = sim.cluster_count
    computed = sim.state.cluster_toughness_scale.numpy()[:n].copy()
    assert set(np.unique(computed)) == {1.0, 10.0}
    inherited = sim.state.cluster_toughness_scale.numpy().copy()
    inherited[:n] = 10.0  # as if every cluster were a half of a straddling one
    sim.state.cluster_toughness_scale.assign(inherited)
    sim.restore(sim.snapshot())
    sim.step()
    sim.update_params(**{"solver.precision": "float64"})
    sim.step()
    np.testing.assert_array_equal(sim.state.cluster_toughness_scale.numpy()[:n], 10.0)
    sim.control.add_spec({"type": "moving_plane", "name": "grip", "normal": (1.0, 0, 0), "offset": 0.25,
                          "velocity": 0.0}, time=sim.time)  # the grip moved: recomputed
    sim.step()
    assert set(np.unique(sim.state.cluster_toughness_scale.numpy()[:n])) == {1.0, 10.0}
    sim.state.cluster_toughness_scale.assign(inherited)
    sim.reset()
    sim.step()
    np.testing.assert_array_equal(sim.state.cluster_toughness_scale.numpy()[:n], computed)


@pytest.mark.parametrize("device", DEVICES)
def test_moving_plane_moves_its_particles_at_its_speed(device):
    sim = bar(device, [{"type": "moving_plane", "name": "grip", "normal": (1.0, 0, 0), "offset": 0.35,
                        "velocity": 0.3, "lifetime": math.inf}])
    mask = held(sim, (1, 0, 0), 0.35)
    assert 0 < mask.sum() < sim.particle_count
    x0 = sim.positions().copy()
    for _ in range(30):
        sim.step()
    moved = sim.positions() - x0
    np.testing.assert_allclose(moved[mask], np.tile([0.3 * 30 * DT, 0, 0], (mask.sum(), 1)), atol=1e-4)
    np.testing.assert_allclose(sim.velocities()[mask], np.tile([0.3, 0, 0], (mask.sum(), 1)), atol=1e-4)
    assert (sim.state.particle_flags.numpy()[: sim.particle_count][mask] & 1).all()
    assert moved[~mask][:, 0].mean() > 0.0  # the rest of the bar is dragged along


@pytest.mark.parametrize("device", DEVICES)
def test_twisting_grip_rotates_at_its_angular_velocity(device):
    omega = 2.0
    sim = bar(device, [{"type": "twisting_plane", "name": "twist", "normal": (1.0, 0, 0), "offset": 0.35,
                        "angular_velocity": omega},
                       {"type": "twisting_plane", "name": "hold", "normal": (-1.0, 0, 0), "offset": 0.35,
                        "angular_velocity": 0.0}])
    mask = held(sim, (1, 0, 0), 0.35)
    other = held(sim, (-1, 0, 0), 0.35)
    x0 = sim.positions()[mask].astype(np.float64)
    still = sim.positions()[other].astype(np.float64)
    steps = 45
    for _ in range(steps):
        sim.step()
    x1 = sim.positions()[mask].astype(np.float64)
    angle = omega * steps * DT
    c, s = math.cos(angle), math.sin(angle)
    rot = np.array([[1, 0, 0], [0, c, -s], [0, s, c]])  # about +x through the origin (offset * normal)
    np.testing.assert_allclose(x1, x0 @ rot.T, atol=2e-4)
    # radii about the axis are kept (no outward spiral)
    np.testing.assert_allclose(np.linalg.norm(x1[:, 1:], axis=1), np.linalg.norm(x0[:, 1:], axis=1), atol=2e-4)
    # the grip with zero angular velocity holds its particles where they were
    assert other.any()
    np.testing.assert_allclose(sim.positions()[other], still, atol=2e-4)


def test_tilting_plane_rotates_about_its_tilt_axis():
    omega = 1.0
    sim = bar("cpu", [{"type": "tilting_plane", "name": "tilt", "normal": (1.0, 0, 0), "tilt": (0, 0, 1.0),
                       "offset": 0.35, "angular_velocity": omega}])
    mask = held(sim, (1, 0, 0), 0.35)
    x0 = sim.positions()[mask].astype(np.float64)
    for _ in range(30):
        sim.step()
    angle = omega * 30 * DT
    c, s = math.cos(angle), math.sin(angle)
    pivot = np.array([0.35, 0, 0])
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    np.testing.assert_allclose(sim.positions()[mask], (x0 - pivot) @ rot.T + pivot, atol=2e-4)


def test_constraint_plane_pins_particles_at_rest():
    sim = bar("cpu", [{"type": "constraint_plane", "name": "wall", "normal": (-1.0, 0, 0), "offset": 0.35}],
              **{"solver.gravity": (0, -9.81, 0)})
    mask = held(sim, (-1, 0, 0), 0.35)
    rest = sim.state.topology.rest_positions.numpy()[: sim.particle_count]
    for _ in range(60):
        sim.step()
    np.testing.assert_allclose(sim.positions()[mask], rest[mask], atol=1e-6)
    assert sim.positions()[~mask][:, 1].mean() < -0.01  # the free end sags (a cantilever)
    assert np.isfinite(sim.positions()).all()


def test_lifetime_ends_the_interaction():
    sim = bar("cpu", [{"type": "moving_plane", "name": "grip", "normal": (1.0, 0, 0), "offset": 0.35,
                       "velocity": 0.5, "lifetime": 0.25}], **{"material.damping": 0.5})
    mask = held(sim, (1, 0, 0), 0.35)
    flags = lambda: sim.state.particle_flags.numpy()[: sim.particle_count]
    for _ in range(10):
        sim.step()
    assert (flags()[mask] & 1).all()
    for _ in range(30):  # t = 0.67 s, long past the lifetime
        sim.step()
    assert not (flags() & 1).any(), "released after the lifetime"
    v = sim.velocities()
    assert abs(v[mask][:, 0].mean() - 0.5) > 0.05, "released particles no longer follow the grip"


def test_step_without_a_control_keeps_the_interactions():
    """`Solver.step(state)` after steps with a Control keeps that Control's interactions (the
    grip keeps holding and moving its particles); another Control replaces them."""
    from csm_ros.solver import Control

    sim = bar("cpu", [{"type": "moving_plane", "name": "grip", "normal": (1.0, 0, 0), "offset": 0.3,
                       "velocity": 0.5}])
    mask = held(sim, (1, 0, 0), 0.3)
    sim.step()
    for _ in range(5):
        sim.solver.step(sim.state)
    v = sim.velocities()
    np.testing.assert_allclose(v[mask, 0], 0.5, atol=1e-4)  # still driven by the grip
    sim.solver.step(sim.state, Control())  # an explicitly empty control: the grip is gone
    assert not (sim.state.particle_flags.numpy()[: sim.particle_count] & 1).any()


@pytest.mark.parametrize("enable", ["at_load", "at_runtime"])
def test_grip_straddling_clusters_are_ten_times_tougher(enable):
    """Also when fracture is switched on after the grips were uploaded (the multipliers are
    refreshed in the first step that has the fracture stage)."""
    on = {"fracture.enabled": True, "fracture.toughness": 0.5}
    sim = bar("cpu", [{"type": "moving_plane", "name": "grip", "normal": (1.0, 0, 0), "offset": 0.2,
                       "velocity": 0.0}], **(on if enable == "at_load" else {}))
    sim.step()
    if enable == "at_runtime":
        sim.update_params(**on)
        sim.step()
    topo = sim.state.topology.host()
    mask = held(sim, (1, 0, 0), 0.2)
    h = mask[topo.member_particle]
    both = np.zeros(topo.cluster_count, bool)
    for c in range(topo.cluster_count):
        part = h[topo.cluster_offsets[c]:topo.cluster_offsets[c + 1]]
        both[c] = part.any() and not part.all()
    scale = sim.state.cluster_toughness_scale.numpy()[: topo.cluster_count]
    assert both.any()
    np.testing.assert_array_equal(scale, np.where(both, 10.0, 1.0))


def test_buffer_growth_keeps_the_toughness_multipliers():
    """The multipliers are state rows that a split half inherits (ALGORITHM.md 9.2): growing
    the buffers must not recompute them from the grips (that took the x10 from the halves of
    split straddling clusters)."""
    sim = bar("cpu", [{"type": "moving_plane", "name": "grip", "normal": (1.0, 0, 0), "offset": 0.2,
                       "velocity": 0.0}], **{"fracture.enabled": True, "fracture.toughness": 0.5})
    sim.step()
    n = sim.cluster_count
    inherited = sim.state.cluster_toughness_scale.numpy().copy()
    inherited[:n] = 10.0  # as if every cluster were a half of a straddling one
    sim.state.cluster_toughness_scale.assign(inherited)
    m = sim.model
    sim.state.reallocate(m, tuple(2 * c for c in m.capacities))
    sim.solver.notify_model_changed()
    sim.step()
    assert sim.cluster_count == n
    np.testing.assert_array_equal(sim.state.cluster_toughness_scale.numpy()[:n], 10.0)


@pytest.mark.parametrize("device", DEVICES)
def test_moving_barrier_plane_pushes_the_body_at_its_speed(device):
    sim = bar(device)
    sim.control.set_plane("pusher", point=(-0.6, 0, 0), normal=(1, 0, 0), velocity=(0.4, 0, 0), time=sim.time)
    for _ in range(60):
        sim.step()
    plane_x = -0.6 + 0.4 * 60 * DT
    x = sim.positions()
    assert x[:, 0].min() >= plane_x - 1e-5
    assert x[:, 0].min() <= plane_x + 0.1  # pushed along (an elastic body bounces a little ahead)
    assert sim.velocities()[:, 0].mean() >= 0.4 - 0.02  # at least at the plane's speed


def test_cylinder_keeps_particles_outside():
    sim = bar("cpu", [{"type": "cylinder", "name": "pole", "axis": (0, 0, 1.0), "support_point": (0.0, -0.3, 0),
                       "radius": 0.2}], **{"solver.gravity": (0, -9.81, 0)})
    for _ in range(60):
        sim.step()
    x = sim.positions().astype(np.float64)
    r = np.linalg.norm(x[:, :2] - np.array([0.0, -0.3]), axis=1)
    assert r.min() >= 0.2 - 1e-4
    assert np.isfinite(x).all()


def test_projectile_transfers_momentum_of_the_right_sign_and_size():
    """A sphere much larger than a free plate, moving along the plate normal, sweeps every
    particle to its own velocity: the plate's momentum approaches M w."""
    sim = bar("cpu", **{"material.stiffness": 0.0, "solver.constraint_iterations": 0})
    m = sim.state.topology.particle_mass.numpy()[: sim.particle_count].astype(np.float64)
    w = np.array([0.0, 0.0, 2.0])
    sim.control.add_projectile(start=(0.0, 0.0, -10.5), velocity=w, radius=10.0, time=sim.time)
    for _ in range(30):
        sim.step()
    p = m @ sim.velocities().astype(np.float64)
    assert p[2] > 0  # the right sign
    assert abs(p[2] - m.sum() * w[2]) < 0.03 * m.sum() * w[2]  # and size
    assert abs(p[0]) < 0.02 * m.sum() * w[2] and abs(p[1]) < 0.02 * m.sum() * w[2]


def test_momentum_scale_adds_velocity_per_reference_step():
    sim = bar("cpu", **{"material.stiffness": 0.0, "solver.constraint_iterations": 0})
    m = sim.state.topology.particle_mass.numpy()[: sim.particle_count].astype(np.float64)
    sim.control.add_projectile(start=(0.0, 0.0, -10.5), velocity=(0, 0, 2.0), radius=10.0, momentum_scale=0.1,
                               time=sim.time)
    for _ in range(30):
        sim.step()
    p = m @ sim.velocities().astype(np.float64)
    assert p[2] > 1.05 * m.sum() * 2.0  # more than the sweep alone


def test_interactions_are_addressable_by_name():
    sim = bar("cpu")
    name = sim.control.add_spec({"type": "moving_plane", "name": "g", "normal": [1, 0, 0], "offset": 0.35,
                                 "velocity": 0.2}, time=sim.time)
    assert name == "g" and sim.control.get("g").speed == 0.2
    sim.step()
    assert sim.solver.pipeline.grips
    sim.control.set_plane("g", point=(0.35, 0, 0), normal=(1, 0, 0), velocity=(0.5, 0, 0))  # re-aim the grip
    assert sim.control.get("g").speed == pytest.approx(0.5)
    with pytest.raises(CommandError, match="unknown"):
        sim.control.remove("nope")
    with pytest.raises(CommandError, match="normal"):
        sim.control.add_spec({"type": "moving_plane", "name": "bad", "normal": [0, 0, 0], "offset": 0.0})
    sim.control.remove("g")
    sim.step()
    assert not sim.solver.pipeline.grips
    assert not (sim.state.particle_flags.numpy() & 1).any()


def two_boxes(device, gap=0.1, **over):
    spacing = 0.05
    a = lattice_box((0.4, 0.2, 0.4), spacing, 0.1, seed=1) + np.array([0, -0.4, 0])
    b = lattice_box((0.3, 0.2, 0.3), spacing, 0.1, seed=2) + np.array([0.05, -0.2 + gap, 0])
    bodies = []
    for name, pts, seed in (("low", a, 1), ("high", b, 2)):
        rng = np.random.default_rng(seed)
        cs = range_clusters(pts, pts[rng.choice(len(pts), 4, replace=False)], 0.2)
        bodies.append(BodySpec(name, pts, np.full(len(pts), 0.01), clusters=cs))
    scene = SceneSpec("stack", bodies, planes=[ground(-0.55)])
    params = {"solver.device": device, "material.stiffness": 0.8, "material.damping": 0.2,
              "solver.substeps": 2, **over}
    return Simulation(scene, scene_params(scene, overrides=params)), spacing, len(a)


@pytest.mark.parametrize("device", DEVICES)
def test_two_bodies_dropped_onto_each_other_do_not_interpenetrate(device):
    sim, spacing, n_low = two_boxes(device)
    assert sim.solver.pipeline.collisions
    deepest = 0.0
    for _ in range(90):
        sim.step()
        x = sim.positions()
        low, high = x[:n_low], x[n_low:]
        # depth of the upper body below the top of the lower one, over the overlap in x/z
        under = (np.abs(high[:, 0] - 0.05) < 0.1) & (np.abs(high[:, 2]) < 0.1)
        top = low[(np.abs(low[:, 0] - 0.05) < 0.1) & (np.abs(low[:, 2]) < 0.1), 1].max()
        deepest = max(deepest, top - high[under, 1].min())
    assert deepest < spacing, f"interpenetration {deepest:.3f} m >= spacing {spacing} m"
    assert x[:, 1].min() >= -0.55 - 1e-4
    assert np.isfinite(x).all()


def test_contact_pass_runs_only_while_the_broad_phase_flags_particles():
    """Far apart, no particle is flagged and the contact passes (contacts, impulses) are
    skipped; once the falling box comes near the lower one, particles of both are flagged
    (those within reach of the other body: once it rests, not the far side of the lower box),
    and clusters of both take the impulses."""
    sim, spacing, n_low = two_boxes("cpu", gap=0.5, **{"solver.gravity": (0.0, -9.81, 0.0)})
    stage = sim.solver.collisions
    flags = []
    for _ in range(60):
        sim.step()
        near = stage.particle_near.numpy()[:sim.particle_count]
        flags.append(int(stage.near_any.numpy()[0]))
        assert flags[-1] == int(near.any())
        touching = stage.contact_weight.numpy()[:sim.particle_count] * near > 0
        if touching.any():
            assert touching[:n_low].any() and touching[n_low:].any()  # both sides of every contact
    # resting on it at the end (slow): the far side of the lower box takes no part
    low = sim.positions()[:n_low, 1]
    assert not near[:n_low][low < low.min() + spacing].any()
    assert flags[0] == 0
    assert max(flags) > 0
    cluster_near = stage.cluster_near.numpy()[:sim.cluster_count]
    host = sim.state.topology.host()
    body = host.particle_body[host.member_particle[host.cluster_offsets[:-1]]]
    assert set(body[cluster_near > 0].tolist()) == {0, 1}  # impulses on both sides


def test_without_collisions_the_bodies_pass_through():
    sim, spacing, n_low = two_boxes("cpu", **{"contact.collisions": False})
    assert not sim.solver.pipeline.collisions
    for _ in range(90):
        sim.step()
    x = sim.positions()
    assert x[n_low:, 1].mean() < x[:n_low, 1].max() - spacing  # sank into the lower body


def _pieces_driven_together(device, seed):
    """Pull a bar in two, then drive the pieces back into each other at 1.2 m/s. Returns the
    most particles that came within half a contact distance of the other piece (as a fraction
    of all), whether the pieces met, whether they kept their order, and whether all stayed finite."""
    scene = box_scene(size=(1.2, 0.2, 0.2), spacing=0.04, n_clusters=12, seed=seed)
    over = {"solver.device": device, "solver.gravity": (0, 0, 0), "fracture.enabled": True, "fracture.toughness": 0.1,
            "material.stiffness": 0.5, "material.damping": 0.1, "solver.substeps": 2}
    sim = Simulation(scene, scene_params(scene, overrides=over))
    x = sim.positions()
    v = np.zeros((sim.model.particle_capacity, 3), np.float32)
    v[: len(x), 0] = np.sign(x[:, 0]) * 0.6
    sim.state.particle_qd.assign(v)
    for _ in range(40):
        sim.step()
    assert sim.solver.fragment_count >= 2 and sim.solver.pipeline.collisions
    sim.update_params(**{"fracture.enabled": False})
    frag = sim.state.particle_fragment.numpy()[: sim.particle_count]
    x = sim.positions()
    # the two halves: the largest piece on each side (the tear may also chip off a few
    # particles, depending on round-off: no test of a chaotic run counts pieces exactly)
    ids, sizes = np.unique(frag, return_counts=True)
    side = np.array([x[frag == f, 0].mean() for f in ids])
    left, right = ids[side < 0][np.argmax(sizes[side < 0])], ids[side > 0][np.argmax(sizes[side > 0])]
    assert sizes[ids == left][0] + sizes[ids == right][0] >= 0.6 * len(x)
    a, b = frag == left, frag == right
    v = np.zeros((sim.model.particle_capacity, 3), np.float32)
    v[: len(x), 0] = np.where(a, 0.6, -0.6)
    sim.state.particle_qd.assign(v)  # drive the pieces back together at 1.2 m/s
    r = sim.state.topology.particle_radius.numpy()[: sim.particle_count]
    rest = sim.state.topology.rest_positions.numpy()[: sim.particle_count].astype(np.float64)
    rest_dist = np.linalg.norm(rest[a][:, None] - rest[b][None], axis=-1)
    # pieces of one body touch at their radii, or at their rest distance where that is closer
    # (a closed crack fits back together); clones of one particle (rest distance ~0) are exempt
    contact = np.minimum(r[a][:, None] + r[b][None], rest_dist)
    checked = rest_dist >= 0.02
    worst, touched = 0, False
    for _ in range(60):
        sim.step()
        x = sim.positions().astype(np.float64)
        d = np.linalg.norm(x[a][:, None] - x[b][None], axis=-1)
        touched |= bool((d[checked] < 1.05 * contact[checked]).any())
        crushed = checked & (d < 0.5 * contact)
        worst = max(worst, int(crushed.any(axis=1).sum() + crushed.any(axis=0).sum()))
    return worst / len(x), touched, bool(x[a, 0].mean() < x[b, 0].mean()), bool(np.isfinite(x).all())


@pytest.mark.parametrize("device", DEVICES)
def test_fragments_do_not_pass_through_each_other(device):
    """Pieces driven back into each other meet, keep their order and stay finite, on four
    bars; how many particles come within half a contact distance depends on the tear (a
    chaotic outcome: measured 0-1.2 % on these bars, 4.2 % on seed 5), so the bound is on the
    median and the worst of them."""
    runs = [_pieces_driven_together(device, seed) for seed in range(4)]
    for crushed, touched, ordered, finite in runs:
        assert touched, "the pieces never met"
        assert ordered, "a piece passed through the other"
        assert finite
    crushed = sorted(r[0] for r in runs)
    assert np.median(crushed) <= 0.01 and crushed[-1] <= 0.05, crushed


def test_shattered_fragments_stay_above_the_ground():
    scene = box_scene(size=(0.6, 0.3, 0.3), spacing=0.05, n_clusters=10, seed=3, planes=[ground(-0.5)],
                      velocity=(0.0, -4.0, 0.0))
    over = {"solver.device": "cpu", "fracture.enabled": True, "fracture.toughness": 0.05, "solver.substeps": 2,
            "material.stiffness": 0.6}
    sim = Simulation(scene, scene_params(scene, overrides=over))
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", "fracture buffers", RuntimeWarning)  # may shatter to the cap
        for step in range(60):
            sim.step()
            assert sim.positions()[:, 1].min() >= -0.5 - 1e-4, f"through the ground at step {step}"
    assert sim.solver.fragment_count > 10 and sim.solver.pipeline.collisions
    assert np.isfinite(sim.velocities()).all()


def _brute_spacing(x, samples=2048, seed=0):
    x = np.asarray(x, np.float64)
    q = x[np.random.default_rng(seed).choice(len(x), size=min(samples, len(x)), replace=False)]
    d2 = ((q[:, None, :] - x[None, :, :]) ** 2).sum(-1)
    d2[d2 == 0.0] = np.inf
    best = d2.min(axis=1)
    return float(np.sqrt(np.median(best[np.isfinite(best)])))


@pytest.mark.parametrize("shape", ["box", "plane", "line", "clumps", "duplicates", "pair"])
def test_body_spacing_matches_the_brute_force_search(shape):
    """The grid search behind the contact radii gives the brute-force answer, also for flat,
    degenerate, clumped and duplicated point sets (its fall-back path)."""
    from csm_ros.solver.contact.collisions import body_spacing

    rng = np.random.default_rng(3)
    x = {"box": lambda: rng.random((3000, 3)),
         "plane": lambda: np.c_[rng.random((2000, 2)), np.zeros(2000)],
         "line": lambda: np.c_[np.linspace(0.0, 1.0, 400), np.zeros((400, 2))],
         "clumps": lambda: np.r_[rng.normal(size=(800, 3)) * 0.01, rng.normal(size=(800, 3)) * 0.01 + 10.0],
         "duplicates": lambda: np.repeat(rng.random((300, 3)), 2, axis=0),
         "pair": lambda: np.array([[0.0, 0.0, 0.0], [1.0, 2.0, 3.0]])}[shape]()
    assert body_spacing(x) == pytest.approx(_brute_spacing(x), rel=1e-12)


@wp.kernel
def _planes_kernel(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), flags: wp.array(dtype=int),
                   planes: PlaneTable, time: float, friction: float, restitution: float,
                   x_out: wp.array(dtype=wp.vec3), v_out: wp.array(dtype=wp.vec3)):
    p = wp.tid()
    xp, vp = plane_contacts(0, x[p], v[p], flags[p], time, planes, friction, restitution)
    x_out[p] = xp
    v_out[p] = vp


@wp.kernel
def _planes_every_sweep(x: wp.array(dtype=wp.vec3), v: wp.array(dtype=wp.vec3), flags: wp.array(dtype=int),
                        planes: PlaneTable, time: float, friction: float, restitution: float,
                        x_out: wp.array(dtype=wp.vec3), v_out: wp.array(dtype=wp.vec3)):
    """`plane_contacts` (profile csm) with every one of its `count` sweeps run, none ended early."""
    p = wp.tid()
    xp = x[p]
    vp = v[p]
    for _sweep in range(planes.count):
        acted = int(0)
        xp, vp, acted = plane_sweep(0, xp, vp, (flags[p] >> 1) - 1, time, planes, friction, restitution)
    x_out[p] = xp
    v_out[p] = vp


@pytest.mark.parametrize("device", DEVICES)
def test_plane_sweeps_end_when_no_plane_acts_and_resolve_a_wedge(device):
    """Random points and velocities around a floor and the two walls of a wedge (one moving,
    one that a grip's particles skip) and a plane not yet alive: `plane_contacts`, which ends
    its sweeps at the first in which no plane acted, gives what running every sweep gives, a point outside every live
    plane is left as it was, and the points inside both walls of the wedge end at most a
    hundredth as deep in them (the corner takes several sweeps). Bit for bit: the sweeps it
    leaves out act on nothing."""
    rng = np.random.default_rng(3)
    n = 4000
    x = rng.uniform(-0.3, 0.3, (n, 3)).astype(np.float32)
    v = rng.normal(0.0, 1.0, (n, 3)).astype(np.float32)
    flags = np.where(rng.random(n) < 0.2, 1 | (1 << 1), 0).astype(np.int32)  # (a fifth held by grip 0)
    s = math.sin(math.radians(60.0))
    normals = np.array([(0.0, 1.0, 0.0), (s, 0.5, 0.0), (-s, 0.5, 0.0), (0.0, 0.0, 1.0)], np.float32)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    planes = {"normal": normals, "offset": np.array([-0.1, -0.05, -0.05, -0.2], np.float32),
              "velocity": np.array([(0, 0, 0), (0, 0, 0), (0.0, 0.3, 0.0), (0, 0, 0)], np.float32),
              "start": np.array([0.0, 0.0, 0.0, 5.0], np.float32), "end": np.array([1e30, 1e30, 1e30, 6.0], np.float32),
              "skip_grip": np.array([-1, 0, -1, -1], np.int32)}
    table = PlaneTable()
    for name, values in planes.items():
        dtype = wp.vec3 if values.ndim == 2 else (int if values.dtype == np.int32 else float)
        setattr(table, name, wp.array(values, dtype=dtype, device=device))
    table.count = len(normals)
    time, friction, restitution = 0.1, 0.3, 0.2
    inputs = [wp.array(x, dtype=wp.vec3, device=device), wp.array(v, dtype=wp.vec3, device=device),
              wp.array(flags, dtype=int, device=device), table, time, friction, restitution]
    results = []
    for kernel in (_planes_kernel, _planes_every_sweep):
        out = [wp.zeros(n, dtype=wp.vec3, device=device), wp.zeros(n, dtype=wp.vec3, device=device)]
        wp.launch(kernel, dim=n, inputs=inputs, outputs=out, device=device)
        results.append([a.numpy() for a in out])
    (got_x, got_v), (want_x, want_v) = results
    assert (got_x == want_x).all() and (got_v == want_v).all()
    live = [0, 1, 2]
    gaps = np.stack([want_x @ normals[k] - (planes["offset"][k] + normals[k] @ planes["velocity"][k] * time)
                     for k in live], 1)
    start = np.stack([x @ normals[k] - (planes["offset"][k] + normals[k] @ planes["velocity"][k] * time)
                      for k in live], 1)
    free = flags == 0
    outside = (start >= 0.0).all(axis=1)
    assert outside.sum() > 100 and (got_x[outside] == x[outside]).all() and (got_v[outside] == v[outside]).all()
    corner = free & (start[:, 1] < 0.0) & (start[:, 2] < 0.0)
    assert corner.sum() > 50 and gaps[corner][:, 1:].min() > 0.01 * start[corner][:, 1:].min()
