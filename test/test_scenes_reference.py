"""Reference JSON scenes (csm_ros.scenes.reference_json): quirks, semantics, every shipped scene."""

from __future__ import annotations

import json
import math
import os
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csm_ros.scenes import SceneError, load_scene  # noqa: E402
from csm_ros.scenes.reference_json import (  # noqa: E402
    REFERENCE_KEYS,
    load_reference_scene,
    strip_json_comments,
)

REFERENCE_DIR = Path(os.environ.get(
    "CSM_REFERENCE_DIR", Path(__file__).resolve().parents[1].parent / "shared" / "reference" / "scenes"))
INPUT = REFERENCE_DIR / "inputFiles"


def _reference_scenes() -> list[Path]:
    if not INPUT.is_dir():
        return []
    return sorted(INPUT.rglob("*.json")) + sorted(INPUT.glob("convergenceTest_*.txt"))


def _need_reference():
    if not INPUT.is_dir():
        pytest.skip(f"reference scenes not found at {REFERENCE_DIR}: they ship with the CI workspace only")


def _quiet_load(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return load_scene(path)


# ------------------------------------------------------------------------- shipped scenes


def test_every_reference_scene_loads():
    _need_reference()
    files = _reference_scenes()
    assert len(files) >= 120
    for path in files:
        scene = _quiet_load(path)
        assert scene.particle_count > 0, path
        for body in scene.bodies:
            assert np.all(np.isfinite(body.positions)) and np.all(body.masses > 0)


@pytest.mark.parametrize("name, particles, bodies", [
    ("brokenHeart.json", 20132, 1),
    ("bunniesCrash.json", 16524, 4),
    ("dropWithHold.json", 10415, 2),
    ("cube.json", 1331, 1),
    ("bunny.json", 16525, 1),
    ("convergenceTest_62.txt", 1000, 1),
    ("CubeComparisons3/10ClustersBlendOurs.json", 1331, 1),
])
def test_reference_particle_counts(name, particles, bodies):
    _need_reference()
    scene = _quiet_load(INPUT / name)
    assert scene.particle_count == particles and len(scene.bodies) == bodies


def test_broken_heart_semantics():
    _need_reference()
    s = load_scene(INPUT / "brokenHeart.json")
    p = s.params
    assert p["material.stiffness"] == 0.8 and p["solver.relaxation"] == 0.3
    assert p["solver.constraint_iterations"] == 4 and p["material.max_stretch"] == 0.5
    assert p["material.damping"] == 0.5 and p["fracture.toughness"] == 0.12 and p["fracture.enabled"] is True
    assert (p["material.yield"], p["material.flow_rate"], p["material.hardening"]) == (0.0, 10.0, 0.05)
    assert p["solver.gravity"] == (0.0, 0.0, 0.0) and p["solver.dt"] == pytest.approx(1 / 60)
    c = s.bodies[0].clustering
    assert (c.n_clusters, c.neighbor_radius, c.kernel, c.algorithm) == (100, 0.09, "invsq", "fuzzy")
    assert [i["name"] for i in s.interactions] == ["moving_plane_0", "moving_plane_1"]
    assert s.interactions[0]["lifetime"] == math.inf and s.interactions[1]["normal"] == (-1.0, 0.0, 0.0)


def test_recluster_quirks():
    _need_reference()
    with pytest.warns(UserWarning) as record:
        s = load_scene(INPUT / "brokenHeartRecluster.json")
    messages = " ".join(str(w.message) for w in record)
    assert "duplicate key 'gravity'" in messages and "one-element array" in messages
    assert s.params["solver.gravity"] == (0.0, 0.0, 0.0)  # the later duplicate wins
    assert s.extra["min_clusters"] == 2 and s.extra["cluster_fp_threshold"] == 1.25
    assert all(i["lifetime"] == 2.0 for i in s.interactions)


def test_other_reference_semantics():
    _need_reference()
    s = _quiet_load(INPUT / "cubeBendAndBreak.json")
    assert s.planes[1].normal == pytest.approx((2**-0.5, 2**-0.5, 0.0))
    assert s.planes[1].offset == pytest.approx(-2 / math.sqrt(2))  # rescaled with the normal
    assert [i["type"] for i in s.interactions] == ["tilting_plane"] * 2
    s = _quiet_load(INPUT / "convergenceTest_1.txt")
    assert s.interactions == [{"type": "constraint_plane", "name": "constraint_plane_0",
                               "normal": (-1.0, 0.0, 0.0), "offset": 0.4}]
    assert s.params["solver.gravity"] == (0.0, -10.0, 0.0) and np.all(s.bodies[0].masses == 0.01)
    assert s.params["fracture.enabled"] is False and s.params["material.flow_rate"] == 0.0
    s = _quiet_load(INPUT / "bunniesCrash.json")
    assert s.bodies[0].velocity == (0.0, 0.0, 0.4) and s.extra["collision_restitution"] == 1.0
    s = _quiet_load(INPUT / "CubeComparisons3/10ClustersBlendOurs.json")
    assert s.bodies[0].clustering.kernel_weight == 1.0  # "kernel weight" read as kernelWeight
    assert s.params["fracture.enabled"] is False and s.extra["self_collisions"] is False
    assert s.initial_stretch == (2.0, 1.0, 1.0)
    with pytest.warns(UserWarning, match="fcm"):
        s = load_scene(INPUT / "CubeComparisons3/10ClustersFCMOurs.json")
    assert s.bodies[0].clustering.kernel == "invsq"
    s = _quiet_load(INPUT / "plinko.json")
    assert len(s.interactions) == 8 and s.interactions[2]["axis"] == pytest.approx((0.1 / math.sqrt(1.01), 0.0, 1 / math.sqrt(1.01)))


# ------------------------------------------------------------------------- synthetic files


def _scene(tmp_path: Path, doc: str | dict, particles: str = "0 0 0\n1 0 0\n0 1 0\n0 0 1\n") -> Path:
    (tmp_path / "inputFiles").mkdir(exist_ok=True)
    (tmp_path / "inputFiles" / "p.txt").write_text(particles)
    path = tmp_path / "inputFiles" / "scene.json"
    path.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return path


def test_comments_strings_and_paths(tmp_path):
    text = """{
      // a comment "with quotes"
      "particleFiles": ["inputFiles/p.txt"], /* block
      comment */ "nClusters": 2, // trailing
      "note//x": "http://example.com/*not a comment*/"
    }"""
    assert '"http://example.com/*not a comment*/"' in strip_json_comments(text)
    with pytest.warns(UserWarning, match="unknown key 'note//x'"):
        s = load_reference_scene(_scene(tmp_path, text))
    assert s.particle_count == 4 and s.bodies[0].name == "p" and s.name == "scene"


def test_reference_defaults(tmp_path):
    s = load_reference_scene(_scene(tmp_path, {"particleFiles": ["inputFiles/p.txt"]}))
    p = s.params
    assert p["solver.constraint_iterations"] == 5 and p["material.stiffness"] == 1.0
    assert p["solver.relaxation"] == 1.0 and p["material.max_stretch"] == 0.1
    assert p["solver.gravity"] == (0.0, -9.81, 0.0) and p["fracture.enabled"] is False
    assert p["fracture.toughness"] == math.inf and p["material.flow_rate"] == 0.0
    assert np.all(s.bodies[0].masses == 0.1) and s.bodies[0].clustering.n_clusters == 1
    assert s.extra["self_collisions"] is True and s.initial_stretch == (1.0, 1.0, 1.0)


def test_mapping_details(tmp_path):
    doc = {
        "particleFiles": ["inputFiles/p.txt"],
        "movingParticleFiles": [{"filename": "inputFiles/p.txt", "scale": 2, "offset": [0, 1, 0],
                                 "velocity": [0, 0, -1]}],
        "maxStretch": 0.3, "gamma": 0.2, "toughness": 0.5, "fracture": "off", "nu": 0, "yield": 0.3,
        "delayRepeatedFracture": "off", "kernelWeight": 3.0, "kernel weight": 1.0,
        "clusteringAlgorithm": 2, "clusterKernel": 2, "nClusters": [3],
        "planes": [[0, 2, 0, -2], [1, 0, 0], [0, 0, 1, 0.5, 9]],
        "gravity": [0, -1],
        "movingPlanes": [{"normal": [0, 0, 1], "offset": [0.5]}],
        "projectiles": [{"start": [0, 0, 0], "velocity": [1, 0, 0]}],
    }
    with pytest.warns(UserWarning) as record:
        s = load_reference_scene(_scene(tmp_path, doc))
    text = " ".join(str(w.message) for w in record)
    assert "one-element array" in text and "not a 3-array" in text and "skipped" in text
    assert [b.name for b in s.bodies] == ["p", "p_1"]
    moved = s.bodies[1]
    assert np.array_equal(moved.positions[1], [2.0, 1.0, 0.0]) and moved.velocity == (0.0, 0.0, -1.0)
    p = s.params
    assert p["material.max_stretch"] == 0.2  # gamma wins
    assert p["fracture.enabled"] is False and p["fracture.toughness"] == 0.5
    assert p["material.flow_rate"] == 0.0 and p["fracture.delay_repeated"] is False
    assert p["solver.gravity"] == (0.0, -9.81, 0.0)
    c = s.bodies[0].clustering
    assert (c.algorithm, c.kernel, c.kernel_weight, c.n_clusters) == ("random", "poly6", 3.0, 3)
    assert len(s.planes) == 1 and s.planes[0].normal == (0.0, 1.0, 0.0) and s.planes[0].offset == -1.0
    mp, pr = s.interactions
    assert mp["offset"] == 0.5 and mp["velocity"] == 0.0 and mp["lifetime"] == math.inf
    assert pr["radius"] == 0.0 and pr["momentum_scale"] == 0.0  # missing sub-fields read as 0


def test_particle_file_reading(tmp_path):
    s = load_reference_scene(_scene(tmp_path, {"particleFiles": ["inputFiles/p.txt"]},
                                    particles="\n0 0 0\n\n 1 2 3   4 5\n6\n"))
    assert s.bodies[0].positions.tolist() == [[0, 0, 0], [1, 2, 3], [4, 5, 6]]
    with pytest.warns(UserWarning, match="stopped reading"):
        s = load_reference_scene(_scene(tmp_path, {"particleFiles": ["inputFiles/p.txt"]},
                                        particles="0 0 0\n1 1 1\nend 2 2 2\n"))
    assert len(s.bodies[0].positions) == 2


@pytest.mark.parametrize("doc, key, reason", [
    ({"particleFiles": ["inputFiles/missing.txt"]}, "particleFiles[0]", "not found"),
    ({"movingParticleFiles": [{"filename": "nope.txt"}]}, "movingParticleFiles[0].filename", "not found"),
    ({"movingParticleFiles": [{"scale": 1}]}, "movingParticleFiles[0]", "filename"),
    ({"particleFiles": []}, "particleFiles", "no particles"),
    ('{"particleFiles": ["inputFiles/p.txt"], "alpha": NaN}', "alpha", "finite"),
    ('{"particleFiles": ["inputFiles/p.txt"], "dt": 1e999}', "dt", "finite"),
    ({"particleFiles": ["inputFiles/p.txt"], "mass": 0}, "mass", "> 0"),
    ({"particleFiles": ["inputFiles/p.txt"], "mass": -1}, "mass", "> 0"),
    ({"particleFiles": ["inputFiles/p.txt"], "alpha": "stiff"}, "alpha", "expected a number"),
    ({"particleFiles": ["inputFiles/p.txt"], "alpha": 5.0}, "alpha", "above the maximum"),
    ({"particleFiles": ["inputFiles/p.txt"], "nClusters": 2.5}, "nClusters", "integer"),
    ({"particleFiles": ["inputFiles/p.txt"], "nClusters": 9}, "nClusters", "clusters for only"),
    ({"particleFiles": ["inputFiles/p.txt"], "neighborRadius": 0}, "neighborRadius", "> 0"),
    ({"particleFiles": ["inputFiles/p.txt"], "clusterKernel": 7}, "clusterKernel", "0..4"),
    ({"particleFiles": ["inputFiles/p.txt"], "gravity": [0, "x", 0]}, "gravity[1]", "expected a number"),
    ({"particleFiles": ["inputFiles/p.txt"], "planes": [[0, 0, 0, 1]]}, "planes[0]", "normalised"),
    ({"particleFiles": ["inputFiles/p.txt"], "movingPlanes": [{"offset": 1}]}, "movingPlanes[0].normal", "normalised"),
    ({"particleFiles": ["inputFiles/p.txt"], "movingPlanes": [{"normal": [1, 0, 0], "velocity": [1, 2]}]},
     "movingPlanes[0].velocity", "expected a number"),
    ({"particleFiles": ["inputFiles/p.txt"], "initialStretch": [1, -1, 1]}, "initialStretch", "> 0"),
    # errors of obstacle fields name the file's keys, not the fields they are read into
    ({"particleFiles": ["inputFiles/p.txt"], "cylinders": [{"normal": [0, 1, 0], "supportPoint": [1e308, 0, 0],
                                                            "radius": 0.1}]}, "cylinders[0].supportPoint", "<= 1e+06"),
    ({"particleFiles": ["inputFiles/p.txt"], "twistingPlanes": [{"normal": [1, 0, 0], "angularVelocity": 1e300}]},
     "twistingPlanes[0].angularVelocity", "<= 1e+06"),
    ({"particleFiles": ["inputFiles/p.txt"], "constraintPlanes": [{"x": 1e300}]}, "constraintPlanes[0].x", "1e+06"),
    ('{"particleFiles": [', "(file)", "invalid JSON"),
    ("[1, 2]", "(file)", "JSON object"),
])
def test_reference_errors(tmp_path, doc, key, reason):
    path = _scene(tmp_path, doc)
    with pytest.raises(SceneError) as info, warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load_reference_scene(path)
    assert str(info.value).startswith(f"{path}: {key}: "), str(info.value)
    assert reason in info.value.reason, str(info.value)


def test_nan_in_particle_file_and_unreadable(tmp_path):
    path = _scene(tmp_path, {"particleFiles": ["inputFiles/p.txt"]}, particles="0 0 0\n1 inf 0\n")
    with pytest.raises(SceneError, match=r"scene.json: particleFiles\[0\]: .*NaN/Inf"):
        load_reference_scene(path)
    with pytest.raises(SceneError, match=r"\(file\): cannot read"):
        load_reference_scene(tmp_path / "none.json")


def test_reference_key_table_covers_section_12():
    for key in ("particleFiles", "movingParticleFiles", "mass", "neighborRadius", "nClusters", "neighborRadiusMax",
                "nClustersMax", "clusterItersMax", "clusteringAlgorithm", "clusterKernel", "kernelWeight",
                "blackhole", "clusterOverlap", "dt", "numConstraintIters", "alpha", "omega", "maxStretch", "gamma",
                "springDamping", "toughness", "toughnessBoost", "toughnessFalloff", "yield", "nu", "hardening",
                "collisionRestitution", "collisionGeometryThreshold", "outlierThreshold", "fracture",
                "delayRepeatedFracture", "selfCollisions", "gravity", "planes", "movingPlanes", "twistingPlanes",
                "tiltingPlanes", "constraintPlanes", "projectiles", "cylinders", "initialStretch",
                "clusterFpThreshold", "clusterFadeIn", "clusterFadeOut", "minClusters"):
        assert key in REFERENCE_KEYS
