"""The bundled scene library: every scene loads and validates, every node params file names a
scene, and each scene does what its name says.

Behaviour tests run the real bundled scenes on the CPU unless a test says how it was reduced
(the scenes are cheap enough: the slowest, the 20k-particle plates, take about 10 s here).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import yaml

from csm_ros.scenes import list_scenes, load_scene, scene_path
from csm_ros.scenes.library import DATA_DIR
from csm_ros.scenes.yaml_scene import scene_from_dict
from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.contact.collisions import body_spacing
from factories import deep_inside

ROOT = Path(__file__).resolve().parent.parent
CONFIGS = sorted((ROOT / "config").glob("*.yaml"))
BUNDLED = ("bar", "broken_heart", "twisting_bar", "twisting_bar_fracture", "projectile_plate_brittle",
           "projectile_plate_ductile", "fracturing_ball", "drop_with_hold", "pile", "gripper")
#: scene -> particle count of the reference scene it mirrors (its bodies' files)
REFERENCE_COUNTS = {"twisting_bar": 5317, "twisting_bar_fracture": 5317, "projectile_plate_brittle": 20335,
                    "projectile_plate_ductile": 20335, "fracturing_ball": 5098, "drop_with_hold": 5317 + 5098}


def simulation(name: str, **overrides) -> Simulation:
    scene = load_scene(name)
    return Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu", **overrides}))


def run(sim: Simulation, seconds: float, check=None) -> None:
    for _ in range(round(seconds / sim.params.solver_dt)):
        sim.step()
        if check is not None:
            check(sim)
    assert np.isfinite(sim.positions()).all()


def fragment_sizes(sim: Simulation) -> np.ndarray:
    """Particle counts of the fragments, largest first."""
    return np.sort(np.unique(sim.point_fields()["fragment"], return_counts=True)[1])[::-1]


def body_slices(sim: Simulation) -> list[slice]:
    """Particle ranges of the scene's bodies (valid while no particle was cloned)."""
    sizes = np.cumsum([0] + [len(b.positions) for b in sim.scene.bodies])
    assert sim.particle_count == sizes[-1]
    return [slice(a, b) for a, b in zip(sizes[:-1], sizes[1:])]


# -- the library --------------------------------------------------------------------------------

def test_the_library_has_every_scene():
    assert sorted(BUNDLED) == list_scenes()


@pytest.mark.parametrize("name", BUNDLED)
def test_bundled_scene_loads_and_validates(name):
    path = scene_path(name)
    text = path.read_text(encoding="utf-8")
    assert text.startswith("# "), "each scene file opens with a comment saying what it shows"
    doc = yaml.safe_load(text)
    scene = load_scene(name)
    again = scene_from_dict(doc, path)  # the same document through the validator directly
    assert scene.name == again.name == name == doc["name"]
    assert doc.get("description")
    assert [len(b.positions) for b in scene.bodies] == [len(b.positions) for b in again.bodies]
    for body in scene.bodies:
        assert np.isfinite(body.positions).all() and len(body.positions) > 100
    if name in REFERENCE_COUNTS:
        n = sum(len(b.positions) for b in scene.bodies)
        assert abs(n - REFERENCE_COUNTS[name]) <= 0.02 * REFERENCE_COUNTS[name], n
    names = [b.name for b in scene.bodies] + [p.name for p in scene.planes] + [i["name"] for i in scene.interactions]
    assert len(names) == len(set(names))


def test_bundled_scenes_are_procedural():
    """No particle, mesh or cluster file is shipped with the bundled scenes."""
    assert sorted(p.suffix for p in DATA_DIR.iterdir() if p.is_file()) == [".yaml"] * len(BUNDLED)
    for name in BUNDLED:
        for body in yaml.safe_load(scene_path(name).read_text())["bodies"]:
            assert "shape" in body and not {"mesh", "particles", "clusters_file"} & set(body)


@pytest.mark.parametrize("config", CONFIGS, ids=[p.stem for p in CONFIGS])
def test_config_names_an_existing_scene(config):
    doc = yaml.safe_load(config.read_text())
    params = doc["/**/csm_node"]["ros__parameters"]
    assert params["scene"] in list_scenes()
    assert params["scene"] == config.stem


def test_every_bundled_scene_has_a_config():
    assert sorted(p.stem for p in CONFIGS) == list_scenes()


# -- behaviour ----------------------------------------------------------------------------------

def test_broken_heart_tears_into_two_halves_through_the_middle():
    """The real scene for 8 s (issue 14): as the reference brokenHeart.json does in the paper, the
    grips pull the heart into two halves, one on each side of x = 0, split near the middle rather
    than a piece torn off at a grip (the grips hold |x| > 0.4 m)."""
    sim = simulation("broken_heart")
    run(sim, 8.0)
    fragment = sim.point_fields()["fragment"]
    rest_x = sim.state.topology.rest_positions.numpy()[: sim.particle_count, 0].astype(np.float64)
    ids, counts = np.unique(fragment, return_counts=True)
    halves = ids[np.argsort(counts)[::-1][:2]]
    sizes = [np.count_nonzero(fragment == i) for i in halves]
    assert len(ids) >= 2 and min(sizes) >= 0.3 * sim.particle_count, f"not two halves: {sorted(counts)[::-1][:4]}"
    sides = [np.sign(np.median(rest_x[fragment == i])) for i in halves]
    assert sides[0] * sides[1] < 0, "both large pieces lie on the same side"
    for i, side in zip(halves, sides):  # (at rest) no more than 1 % of a half lies 0.25 m past x = 0
        assert np.quantile(-side * rest_x[fragment == i], 0.99) < 0.25


def test_twisting_bar_turns_its_ends_at_omega_and_stays_one_piece():
    """The real scene for 2 s: the held ends turn at 0.3 rad/s in opposite senses about x."""
    sim = simulation("twisting_bar")
    assert not sim.solver.pipeline.fracture and sim.solver.pipeline.plastic
    rest = sim.state.topology.rest_positions.numpy()[: sim.particle_count].astype(np.float64)
    run(sim, 2.0)
    x = sim.positions().astype(np.float64)
    omega, t = 0.3, sim.time
    for sign in (1.0, -1.0):
        held = sign * rest[:, 0] > 0.7
        r0, r1 = rest[held][:, 1:], x[held][:, 1:]
        far = np.linalg.norm(r0, axis=1) > 0.05
        # rotation about +x: angle from (y, z) at rest to (y, z) now
        angle = np.arctan2(r0[far, 0] * r1[far, 1] - r0[far, 1] * r1[far, 0], (r0[far] * r1[far]).sum(1))
        np.testing.assert_allclose(np.median(angle), sign * omega * t, atol=0.02)
        np.testing.assert_allclose(x[held, 0], rest[held, 0], atol=0.02)  # held, not drifting
    middle = np.abs(rest[:, 0]) < 0.1
    twist = np.arctan2(x[middle, 2], x[middle, 1]) - np.arctan2(rest[middle, 2], rest[middle, 1])
    assert np.abs(np.median(np.angle(np.exp(1j * twist)))) < 0.1  # the middle stays put: twisted
    assert fragment_sizes(sim).tolist() == [sim.particle_count]


def test_twisting_bar_fracture_tears_through_its_twisted_middle():
    """Issue 3 acceptance test on the real bundled scene (5317 particles, 50 clusters), 7 s: the
    bar comes apart between the grips (|x| > 0.7 m held), each grip keeping a large piece that
    reaches into the twisted part, not a bar that only sheds chips or tears at a grip."""
    sim = simulation("twisting_bar_fracture")
    assert sim.solver.pipeline.fracture and sim.solver.pipeline.plastic
    run(sim, 7.0)
    fragment = sim.point_fields()["fragment"]
    rest_x = sim.state.topology.rest_positions.numpy()[: sim.particle_count, 0].astype(np.float64)
    ends = []
    for side in (1.0, -1.0):  # the piece holding most of this grip's particles
        held = fragment[side * rest_x > 0.7]
        ids, counts = np.unique(held, return_counts=True)
        ends.append(ids[np.argmax(counts)])
    assert ends[0] != ends[1], f"the bar is not torn through: {fragment_sizes(sim)[:5].tolist()}"
    for piece in ends:
        x = np.abs(rest_x[fragment == piece])
        assert len(x) >= 0.15 * sim.particle_count, f"only chips broke off: {fragment_sizes(sim)[:5].tolist()}"
        assert np.quantile(x, 0.01) < 0.6, "torn at a grip"


def test_projectile_plates_brittle_shatters_more_than_ductile():
    """The real scenes for 3.5 s: the brittle plate shatters, the ductile one tears in fewer pieces."""
    sims = {}
    for name in ("projectile_plate_brittle", "projectile_plate_ductile"):
        sims[name] = sim = simulation(name)
        run(sim, 3.5)
    brittle = fragment_sizes(sims["projectile_plate_brittle"])
    ductile = fragment_sizes(sims["projectile_plate_ductile"])
    assert len(brittle) >= 5, brittle[:8].tolist()
    assert len(ductile) >= 2, "the ductile plate tears"
    assert len(brittle) > len(ductile), (len(brittle), len(ductile))
    for sizes in (brittle, ductile):  # the held plate stays the largest piece
        assert sizes[0] > 0.5 * sizes.sum()


def test_fracturing_ball_breaks_on_the_ground_and_stays_above_it():
    """The real scene for 1.6 s (impact at about 0.6 s)."""
    sim = simulation("fracturing_ball")
    ground = sim.scene.planes[0].offset

    def above_ground(s):
        assert s.positions()[:, 1].min() >= ground - 1e-4, f"through the ground at t = {s.time:.3f} s"

    run(sim, 1.6, above_ground)
    sizes = fragment_sizes(sim)
    assert len(sizes) >= 3
    assert sizes[1] >= 0.03 * sizes.sum(), f"only chips broke off: {sizes[:5].tolist()}"


def test_drop_with_hold_ball_lands_on_the_sagging_bar_without_passing_through():
    """The real scene for 4 s: the ball lands (about 1.3 s), bounces on the soft bar and never
    gets through it; the held bar sags under the impact. (The landing ball does dent the bar
    by a few particle spacings for a moment: see the README's scene notes.)"""
    sim = simulation("drop_with_hold")
    bar, ball = body_slices(sim)
    rest = sim.state.topology.rest_positions.numpy()[: sim.particle_count].astype(np.float64)
    column = lambda p: (np.abs(p[:, 0]) < 0.15) & (np.abs(p[:, 2]) < 0.15)  # noqa: E731
    middle, ends = np.abs(rest[bar, 0]) < 0.2, np.abs(rest[bar, 0]) > 0.75
    lowest_over_bar_centre, sag = np.inf, 0.0

    def watch(s):
        nonlocal lowest_over_bar_centre, sag
        x = s.positions().astype(np.float64)
        b, s_ = x[bar], x[ball]
        lowest_over_bar_centre = min(lowest_over_bar_centre, s_[column(s_), 1].min() - b[column(b), 1].mean())
        sag = max(sag, b[ends, 1].mean() - b[middle, 1].mean())

    run(sim, 4.0, watch)
    x = sim.positions().astype(np.float64)
    assert lowest_over_bar_centre > 0.0, "the ball reached the bar's mid-plane"
    assert x[ball][column(x[ball]), 1].min() > x[bar][column(x[bar]), 1].mean(), "passed through"
    assert x[ball, 1].mean() > x[bar, 1].max(), "the ball ends above the bar"
    assert sag > 0.03, f"the bar did not sag ({sag:.3f} m)"
    np.testing.assert_allclose(x[bar][ends], rest[bar][ends], atol=1e-3)  # the grips hold


def test_pile_bodies_rest_on_each_other_without_interpenetrating():
    """The real scene for 6 s: four bodies with their own materials settle in a pile. The
    slab lands on the ground, the balls on the slab, the cube whole in the saddle between the
    two balls, where it stays (the soft ball gives under it: a cradle, not two points of
    contact); nothing sinks into what it rests on (measured: no particle deeper than a spacing
    in another body at any whole second from 1 s to 12 s; over seconds 2-12 the cube's centre
    sinks by about 1.5 mm/s and the plastic shell creeps outwards by about 5 mm/s under the
    cube's wedge)."""
    sim = simulation("pile")
    assert sim.solver.pipeline.collisions and sim.solver.pipeline.plastic
    assert len({tuple(sorted(b.material.items())) for b in sim.scene.bodies}) == len(sim.scene.bodies)
    slices = body_slices(sim)
    spacing = max(body_spacing(b.positions) for b in sim.scene.bodies)
    run(sim, 5.5)
    centroids = [sim.positions()[s].mean(0) for s in slices]
    run(sim, 0.5)
    frag = sim.point_fields()["fragment"]
    x = sim.positions().astype(np.float64)
    if sim.particle_count != slices[-1].stop:  # a body fractured: bodies by fragment origin are gone
        pytest.fail("a pile body fractured; this test expects the bodies to stay whole")
    assert x[:, 1].min() >= -1e-4
    # settled: no body's centre rose or sank by 5 cm over the last 0.5 s (particle velocities are
    # no measure here: contact corrections keep a few percent of the particles moving, and the
    # cube still creeps down its saddle by a few mm per 0.5 s)
    moved = [abs(x[s, 1].mean() - c[1]) for s, c in zip(slices, centroids)]
    assert max(moved) < 0.05, f"the pile has not come to rest: {np.round(moved, 3).tolist()}"
    top = [x[s, 1].max() for s in slices]
    assert max(top[1:]) > top[0] + 0.1, "the bodies lie on the slab, not sunk into it"
    for i, a in enumerate(slices):
        for j, b in enumerate(slices):
            if i != j:
                deep = deep_inside(x[a], x[b], spacing)
                assert deep <= 0.01 * (a.stop - a.start), \
                    f"{deep} particles of {sim.scene.bodies[i].name} lie deeper than a spacing in {sim.scene.bodies[j].name}"
    assert len(np.unique(frag)) >= len(slices)


def test_bar_falls_onto_the_ground_and_comes_to_rest_in_shape():
    """The real scene for 4 s: the elastic bar falls 0.8 m, lands without passing the ground
    plane, comes to rest on it and keeps its shape (elastic: the rest shape, rigidly moved)."""
    sim = simulation("bar")
    ground = sim.scene.planes[0].offset
    rest = sim.state.topology.rest_positions.numpy()[: sim.particle_count].astype(np.float64)
    lowest = np.inf

    def watch(s):
        nonlocal lowest
        lowest = min(lowest, float(s.positions()[:, 1].min()))

    run(sim, 4.0, watch)
    x = sim.positions().astype(np.float64)
    v = sim.velocities().astype(np.float64)
    assert lowest >= ground - 0.02, f"through the ground: y min {lowest:.3f} m"
    assert x[:, 1].min() < ground + 0.02, "it did not land"
    assert np.sqrt((v * v).sum(1).mean()) < 0.1, "not at rest (it lands at about 4 m/s)"
    # best rigid fit of the rest shape (Kabsch): an elastic bar is back in shape up to a few mm
    a, b = rest - rest.mean(0), x - x.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(u @ vt))
    r = u @ np.diag([1.0, 1.0, d]) @ vt
    shape_error = np.sqrt((((a @ r) - b) ** 2).sum(1).mean())
    assert shape_error < 0.01, f"not back in shape: RMS {shape_error:.4f} m from the rigidly moved rest shape"


def test_gripper_script_squeezes_the_ball_then_tears_the_bar():
    """The bundled gripper scene driven by csm_gripper's script (headless): the fingers feel the
    ball, release it, grasp the bar's free end, the pull rises, the bar tears, the pull drops and
    the torn piece goes up with the fingers."""
    from csm_ros.demo.gripper import LEAD, duration, finger_poses

    sim = simulation("gripper")
    fingers = {n: sim.control.get(n) for n in ("finger_left", "finger_right")}
    pull, squeeze, pieces = [], [], []
    while sim.time < duration() - 1e-9:
        positions, _ = finger_poses(sim.time + LEAD)
        for name, c in fingers.items():
            c.accept_pose(positions[name], (0.0, 0.0, 0.0, 1.0), sim.time + LEAD)
            c.set_grasp(finger_poses(sim.time)[1])
        sim.step()
        w = sim.solver.collider_stage.wrenches()
        pull.append((sim.time, w["finger_left"].force[0] + w["finger_right"].force[0]))
        squeeze.append((sim.time, w["finger_left"].force[2] - w["finger_right"].force[2]))
        pieces.append(sim.solver.fragment_count)
    t, f = np.array(pull).T
    ball = np.array([s for tt, s in squeeze if 0.5 < tt < 1.6])
    assert ball.max() > 0.2  # the ball pushes the fingers apart
    assert abs(np.array([s for tt, s in squeeze if 2.0 < tt < 3.4])).max() == 0.0  # released
    grasped = (t > 3.5) & (t < 6.5)
    peak = int(np.argmax(np.where(grasped, f, -np.inf)))
    assert f[peak] > 0.3 and pieces[-1] > pieces[int(np.searchsorted(t, 3.5))]  # pulled, then torn
    assert np.abs(f[(t > t[peak] + 1.0) & (t < 6.4)]).mean() < 0.5 * f[peak]  # the pull dropped
    held = sim.solver.collider_stage.grasp_slot.numpy()[:sim.particle_count] > 0
    x = sim.positions()
    assert held.sum() >= 4 and x[held, 1].min() > 0.2  # the torn piece hangs from the raised fingers
