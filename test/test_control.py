"""Control: timed commands default to the current step boundary, projectiles have a lifetime
and a cap, scene interaction specs round-trip, `solver.seed` draws another clustering."""

from __future__ import annotations

import numpy as np
import pytest

from csm_ros.scenes import load_scene
from csm_ros.scenes.library import list_scenes
from csm_ros.solver import CommandError, Control, Simulation, scene_params
from csm_ros.solver.commands.interactions import Projectile
from csm_ros.spec.scene import BodySpec, ClusteringSpec, SceneSpec
from factories import box_scene


def small(**params) -> Simulation:
    scene = box_scene(size=(0.4, 0.2, 0.2), spacing=0.05, n_clusters=4,
                      params={"solver.device": "cpu", "solver.gravity": (0.0, 0.0, 0.0), **params})
    return Simulation(scene, scene_params(scene))


def run_for(sim, seconds):
    while sim.time < seconds - 1e-9:
        sim.step()


def test_timed_commands_default_to_the_current_time():
    """Control.add_spec / add_projectile / set_plane defaulted to time 0: a projectile fired at
    t = 1 s without a time started 1 s down its path, a plane command was placed as if moving
    since t = 0. Now they are born at the last step boundary."""
    sim = small()
    run_for(sim, 1.0)
    c = sim.control
    c.add_projectile((0.0, 0.0, 5.0), (0.0, 0.0, -1.0), 0.1, name="p")
    np.testing.assert_allclose(c.get("p").center_at(sim.time), (0.0, 0.0, 5.0))
    c.set_plane("wall", (0.0, -1.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.5, 0.0))
    assert c.get("wall").offset_at(sim.time) == pytest.approx(-1.0)
    name = c.add_spec({"type": "projectile", "start": [1.0, 0.0, 0.0], "velocity": [-1.0, 0.0, 0.0], "radius": 0.05})
    np.testing.assert_allclose(c.get(name).center_at(sim.time), (1.0, 0.0, 0.0))
    c.add_projectile((0.0, 0.0, 5.0), (0.0, 0.0, -1.0), 0.1, name="q", time=0.0)  # an explicit time still counts
    np.testing.assert_allclose(c.get("q").center_at(sim.time), (0.0, 0.0, 5.0 - sim.time))
    with pytest.raises(CommandError, match="finite"):
        c.add_projectile((0, 0, 0), (1, 0, 0), 0.1, time=float("nan"))


def test_projectiles_expire_after_their_lifetime():
    sim = small(**{"projectile.lifetime": 0.5})
    sim.control.add_projectile((0.0, 3.0, 0.0), (0.0, 0.1, 0.0), 0.05, name="slow")
    run_for(sim, 0.45)
    assert isinstance(sim.control.get("slow"), Projectile)
    run_for(sim, 0.6)
    assert sim.control.get("slow") is None and sim.control.expired_projectiles == 1
    assert sim.solver.tables.projectiles.count == 0  # gone from the device table too


def test_projectile_cap_refuses_more_and_a_flood_stays_bounded():
    """10,000 projectiles made a step take 317 ms; at most `projectile.max_count` fly now, the
    rest are refused with a reason (the node counts them as rejected commands)."""
    sim = small(**{"projectile.max_count": 50})
    refused = 0
    for k in range(10_000):
        try:
            sim.control.add_projectile((0.0, 2.0 + k * 1e-3, 0.0), (0.0, 1.0, 0.0), 0.01)
        except CommandError as exc:
            assert "projectile.max_count = 50" in str(exc)
            refused += 1
    assert refused == 10_000 - 50
    sim.step()
    assert sim.solver.tables.projectiles.count == 50
    sim.control.add_projectile((0.0, 2.0, 0.0), (0.0, 1.0, 0.0), 0.01, name="projectile_1")  # replacing adds none
    sim.update_params(**{"projectile.max_count": 60})
    sim.control.add_projectile((0.0, 2.0, 0.0), (0.0, 1.0, 0.0), 0.01)


@pytest.mark.parametrize("name", [n for n in list_scenes() if load_scene(n).interactions])
def test_a_scenes_own_interaction_specs_can_be_added_back(name):
    """Loaded specs hold ``center: None`` for the default axis point; add_spec refused them."""
    control = Control()
    for spec in load_scene(name).interactions:
        added = control.add_spec(dict(spec, name=spec["name"] + "_again"))
        assert type(control.get(added)).__name__ in ("Grip", "BarrierPlane", "Cylinder", "Projectile", "Collider")


def test_solver_seed_draws_another_clustering():
    rng = np.random.default_rng(0)
    pts = rng.uniform(-0.3, 0.3, (400, 3))
    body = BodySpec(name="cloud", positions=pts, masses=np.full(len(pts), 0.01),
                    clustering=ClusteringSpec(n_clusters=6, neighbor_radius=0.25))
    scene = SceneSpec("cloud", [body], params={"solver.device": "cpu"})

    def members(seed):
        sim = Simulation(scene, scene_params(scene, overrides={"solver.seed": seed}))
        t = sim.state.topology.host()
        return t.cluster_offsets.copy(), t.member_particle.copy()

    a, b, again = members(0), members(7), members(7)
    assert all(np.array_equal(x, y) for x, y in zip(b, again))
    assert not all(np.array_equal(x, y) for x, y in zip(a, b))
