"""Every reference scene runs, with its interaction keys honoured (ALGORITHM.md section 12).

Each scene is clustered and stepped twice on the CPU; its JSON obstacle lists must arrive as
named interactions of the same kinds and counts, and the pipeline must run the stages they
need. Skipped (with the reason) when the reference data are absent, as in a user's clone.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from csm_ros.scenes import load_scene
from csm_ros.scenes.reference_json import parse_reference_json
from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.commands.interactions import BarrierPlane, Cylinder, Grip, Projectile
from test_scenes_reference import INPUT, REFERENCE_DIR, _reference_scenes

SCENES = _reference_scenes()
GRIP_KEYS = {"movingPlanes": "moving_plane", "twistingPlanes": "twisting_plane", "tiltingPlanes": "tilting_plane",
             "constraintPlanes": "constraint_plane"}


def _ids(p):
    return str(p.relative_to(INPUT))


@pytest.mark.skipif(not SCENES, reason=f"reference scenes not found at {REFERENCE_DIR}: they ship with the CI "
                                       "workspace only")
@pytest.mark.parametrize("path", SCENES, ids=_ids)
def test_reference_scene_runs_with_its_interactions(path):
    doc = parse_reference_json(path)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scene = load_scene(path)
        sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu"}))
        reports = [sim.step() for _ in range(2)]
    assert np.isfinite(sim.positions()).all() and np.isfinite(sim.velocities()).all()
    items = sim.control.snapshot()[0].values()
    kinds = [i.kind for i in items if isinstance(i, Grip)]
    for key, kind in GRIP_KEYS.items():
        assert kinds.count(kind) == len(doc.get(key) or []), key
    planes = [p for p in (doc.get("planes") or []) if isinstance(p, list) and len(p) == 4]
    assert sum(isinstance(i, BarrierPlane) for i in items) == len(planes)
    assert sum(isinstance(i, Projectile) for i in items) == len(doc.get("projectiles") or [])
    assert sum(isinstance(i, Cylinder) for i in items) == len(doc.get("cylinders") or [])
    stages = reports[-1].stages
    assert ("grips" in stages) == bool(kinds)
    assert ("projectiles" in stages) == any(isinstance(i, Projectile) for i in items)
    collide = len(scene.bodies) > 1 and doc.get("selfCollisions") != "off"
    # with fracture the collision stage is there from the start, gated on the device by the piece count
    breakable = sim.solver.fragment_count > 1 or "fracture" in stages
    assert ("collisions" in stages) == (collide or breakable and doc.get("selfCollisions") != "off")
    assert ("fracture" in stages) == (sim.params.fracture_enabled and np.isfinite(sim.params.fracture_toughness))
