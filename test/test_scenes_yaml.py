"""YAML scenes, bundled scenes and load_scene dispatch (csm_ros.scenes)."""

from __future__ import annotations

import math
import os
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csm_ros.scenes import SceneError, SceneSpec, list_scenes, load_scene, scene_path  # noqa: E402
from csm_ros.scenes.cluster_file import write_cluster_file  # noqa: E402
from csm_ros.scenes.particle_file import write_particle_file  # noqa: E402
from csm_ros.scenes.shapes import write_test_mesh  # noqa: E402
from csm_ros.spec.scene import ClusterSet  # noqa: E402

BODY = """\
bodies:
  - name: cube
    shape: {type: box, size: [0.4, 0.4, 0.4]}
    spacing: 0.05
    clustering: {n_clusters: 4, neighbor_radius: 0.2}
"""


def _write(tmp_path: Path, text: str, name="scene.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def _error(path: Path) -> SceneError:
    with pytest.raises(SceneError) as info:
        load_scene(path)
    return info.value


# --------------------------------------------------------------------------------- bundled


@pytest.fixture(scope="module")
def heart() -> SceneSpec:
    return load_scene("broken_heart")


def test_bundled_names():
    assert {"broken_heart", "bar"} <= set(list_scenes())
    with pytest.raises(SceneError, match="available: .*broken_heart"):
        load_scene("no_such_scene")
    with pytest.raises(SceneError, match="available"):
        scene_path("no_such_scene")


def test_broken_heart_matches_reference_setup(heart):
    assert heart.particle_count == 20132 and len(heart.bodies) == 1
    body = heart.bodies[0]
    assert body.positions.shape == (20132, 3) and np.all(body.masses == 0.1)
    assert np.allclose(body.positions.max(0) - body.positions.min(0), [1.0, 0.9, 0.24], atol=0.03)
    assert body.clustering.n_clusters == 100 and body.clustering.neighbor_radius == 0.09
    p = heart.params
    # the reference runs 4 strain-limiting iterations; 1 gives the same error and the same
    # halves here (benchmarks/ACCURACY.md, the re-run with materials per rate step)
    assert (p["material.stiffness"], p["solver.relaxation"], p["solver.constraint_iterations"]) == (0.8, 0.3, 1)
    assert (p["material.max_stretch"], p["material.damping"], p["fracture.toughness"]) == (0.5, 0.5, 0.12)
    assert (p["material.yield"], p["material.flow_rate"], p["material.hardening"]) == (0.0, 10.0, 0.05)
    assert p["solver.gravity"] == (0.0, 0.0, 0.0) and p["fracture.enabled"] is True
    grips = [i for i in heart.interactions if i["type"] == "moving_plane"]
    assert len(grips) == 2 and {g["normal"] for g in grips} == {(1.0, 0.0, 0.0), (-1.0, 0.0, 0.0)}
    assert all(g["offset"] == 0.4 and g["velocity"] == 0.1 for g in grips)
    held = [(body.positions @ np.array(g["normal"]) > g["offset"]).sum() for g in grips]
    assert all(400 < h < 900 for h in held)  # the reference heart holds 694 / 656


def test_bar_scene():
    bar = load_scene("bar")
    assert bar.particle_count == 5317
    ext = bar.bodies[0].positions.max(0) - bar.bodies[0].positions.min(0)
    assert np.allclose(ext, [2.0, 0.4, 0.4], atol=0.03)
    assert bar.bodies[0].clustering.n_clusters == 40
    assert bar.params["solver.gravity"][1] < 0 and bar.params["fracture.enabled"] is False
    assert [p.name for p in bar.planes] == ["ground"] and bar.planes[0].normal == (0.0, 1.0, 0.0)


def test_bundled_load_is_deterministic(heart):
    again = load_scene("broken_heart")
    assert np.array_equal(again.bodies[0].positions, heart.bodies[0].positions)


# --------------------------------------------------------------------------------- valid files


def test_full_schema(tmp_path):
    (tmp_path / "data").mkdir()
    write_particle_file(tmp_path / "data" / "pts.txt", np.random.default_rng(0).random((30, 3)))
    write_test_mesh(tmp_path / "data" / "ball.stl", "icosphere")
    path = _write(tmp_path, """\
        name: demo
        description: all keys
        params: {solver.dt: 0.01, material.yield: .inf, solver.gravity: [0, -1, 0]}
        bodies:
          - name: a
            shape: {type: shell, inner: 0.2, outer: 0.3}
            count: 500
            seed: 3
            center: [1, 0, 0]
            velocity: [0, 1, 0]
            mass: 0.5
            clustering: {n_clusters: 5, neighbor_radius: 0.2, kernel: blend, kernel_weight: 1.0,
                         algorithm: kmeans, blackhole: 0.0, max_iterations: 50,
                         n_clusters_max: 100, neighbor_radius_max: null, seed: 2}
            material: {material.stiffness: 0.5, fracture.toughness: 1.0}
          - particles: data/pts.txt
            scale: 2.0
            clustering: {n_clusters: 2, neighbor_radius: 1.0}
          - mesh: data/ball.stl
            spacing: 0.1
            scale: 2.0
            clustering: {n_clusters: 3, neighbor_radius: 0.5, algorithm: random}
          - {shape: {type: heart, scale: 0.5}, spacing: 0.04, clustering: {n_clusters: 2, neighbor_radius: 0.2}}
          - {shape: {type: plate, size: [0.5, 0.5], thickness: 0.1}, spacing: 0.05,
             clustering: {n_clusters: 2, neighbor_radius: 0.2}}
        planes: [{name: ground, normal: [0, 2, 0], offset: -2.0}, {normal: [1, 0, 0], offset: -3}]
        interactions:
          - {type: moving_plane, normal: [1, 0, 0], offset: 0.4, velocity: 0.1, lifetime: .inf}
          - {type: twisting_plane, name: twist, normal: [0, 0, 3], offset: 0.3, angular_velocity: 0.3}
          - {type: tilting_plane, normal: [1, 0, 0], tilt: [0, 0, 1], offset: 0.7, width: 1, lifetime: 10}
          - {type: constraint_plane, normal: [-1, 0, 0], offset: 0.4}
          - {type: projectile, start: [0, 0, -1], velocity: [0, 0, 1], radius: 0.1, momentum_scale: 2}
          - {type: cylinder, axis: [0, 0, 2], support_point: [0, -1, 0], radius: 0.3}
          - {type: moving_plane, normal: [-1, 0, 0], offset: 0.4}
        initial_stretch: [2, 1, 1]
        """)
    s = load_scene(path)
    assert s.name == "demo" and s.source == str(path) and len(s.bodies) == 5
    a, pts, ball, hrt, plate = s.bodies
    assert len(a.positions) == 500 and a.velocity == (0.0, 1.0, 0.0) and np.all(a.masses == 0.5)
    r = np.linalg.norm(a.positions - [1, 0, 0], axis=1)
    assert r.min() >= 0.2 - 1e-9 and r.max() <= 0.3 + 1e-9
    assert a.clustering.kernel == "blend" and a.clustering.algorithm == "kmeans" and a.clustering.seed == 2
    assert a.material == {"material.stiffness": 0.5, "fracture.toughness": 1.0}
    assert pts.name == "pts" and len(pts.positions) == 30 and pts.positions.max() <= 2.0
    assert ball.name == "ball" and np.abs(ball.positions).max() <= 1.0 + 1e-9
    assert abs(len(ball.positions) - 4.0 / 3.0 * math.pi * 0.97 / 0.1**3) < 0.06 * 4100
    assert s.params["material.yield"] == math.inf and s.params["solver.gravity"] == (0.0, -1.0, 0.0)
    assert s.planes[0].name == "ground" and s.planes[0].offset == -1.0 and s.planes[1].name == "plane_1"
    names = [i["name"] for i in s.interactions]
    assert names == ["moving_plane_0", "twist", "tilting_plane_0", "constraint_plane_0", "projectile_0",
                     "cylinder_0", "moving_plane_1"]
    assert s.interactions[1]["normal"] == (0.0, 0.0, 1.0) and s.interactions[1]["offset"] == pytest.approx(0.1)
    assert s.interactions[5]["axis"] == (0.0, 0.0, 1.0)
    assert s.interactions[0]["lifetime"] == math.inf and s.interactions[2]["width"] == 1.0
    assert s.initial_stretch == (2.0, 1.0, 1.0)


def test_explicit_clusters_file(tmp_path):
    pts = np.random.default_rng(0).random((10, 3))
    write_particle_file(tmp_path / "p.txt", pts)
    cs = ClusterSet(offsets=np.array([0, 6, 10]), particles=np.arange(10), weights=np.linspace(0.1, 1.0, 10) / 3.0)
    write_cluster_file(tmp_path / "c.txt", cs)
    path = _write(tmp_path, "bodies: [{particles: p.txt, clusters_file: c.txt}]\n")
    body = load_scene(path).bodies[0]
    assert np.array_equal(body.positions, pts)
    assert body.clusters.weights.tobytes() == cs.weights.tobytes()
    (tmp_path / "c.txt").write_text("csm_clusters 1\ncluster 1\n0 1.0\n")
    err = _error(path)
    assert str(err).startswith(f"{tmp_path / 'c.txt'}: clusters: ") and "in no cluster" in str(err)


# --------------------------------------------------------------------------------- errors


ERROR_CASES = [
    # (yaml text, key, fragment of the reason)
    ("foo: 1\n" + BODY, "foo", "unknown key"),
    (BODY.replace("    spacing: 0.05\n", "    spacing: 0.05\n    colour: red\n"), "bodies[0].colour", "unknown key"),
    (BODY.replace("neighbor_radius: 0.2}", "neighbor_radius: 0.2, neighbor_radius: 0.3}"), "(file)", "duplicate key"),
    (BODY.replace("neighbor_radius: 0.2", "neighbour_radius: 0.2"), "bodies[0].clustering.neighbour_radius", "unknown"),
    (BODY.replace("size: [0.4, 0.4, 0.4]", "size: [0.4, 0.4, 0.4], radius: 1"), "bodies[0].shape.radius", "unknown"),
    ("params: {material.stifness: 1}\n" + BODY, "params.material.stifness", "unknown parameter"),
    ("params: {scene: bar}\n" + BODY, "params.scene", "unknown parameter"),
    ("params: {solver.dt: .nan}\n" + BODY, "params.solver.dt", "NaN"),
    ("params: {material.stiffness: .inf}\n" + BODY, "params.material.stiffness", "above the maximum"),
    ("params: {solver.dt: fast}\n" + BODY, "params.solver.dt", "expected a number"),
    ("params: {solver.gravity: [0, .nan, 0]}\n" + BODY, "params.solver.gravity", "NaN"),
    (BODY + "    mass: .nan\n", "bodies[0].mass", "NaN"),
    (BODY + "    mass: .inf\n", "bodies[0].mass", "finite"),
    (BODY + "    mass: 0\n", "bodies[0].mass", "> 0"),
    (BODY + "    mass: -1\n", "bodies[0].mass", "> 0"),
    (BODY + "    mass: heavy\n", "bodies[0].mass", "expected a number"),
    (BODY + "    center: [0, .inf, 0]\n", "bodies[0].center[1]", "finite"),
    ("bodies: [{particles: p.txt, scale: 1.0e+308, center: [1.0e+308, 0, 0], clustering: {n_clusters: 1, neighbor_radius: 1}}]",
     "bodies[0]", "not finite"),
    (BODY + "    velocity: [0, 0]\n", "bodies[0].velocity", "3 numbers"),
    (BODY.replace("spacing: 0.05", "spacing: .nan"), "bodies[0].spacing", "NaN"),
    (BODY.replace("spacing: 0.05", "spacing: -0.05"), "bodies[0].spacing", "> 0"),
    (BODY.replace("spacing: 0.05", "count: 2.5"), "bodies[0].count", "integer"),
    (BODY.replace("spacing: 0.05", "count: true"), "bodies[0].count", "integer"),
    (BODY.replace("spacing: 0.05", "spacing: 0.05\n    count: 10"), "bodies[0]", "exactly one of spacing or count"),
    (BODY.replace("spacing: 0.05", "spacing: 1.0e-6"), "bodies[0]", "too small"),
    (BODY.replace("spacing: 0.05", "count: 100000000"), "bodies[0].count", "at most"),
    (BODY.replace("n_clusters: 4", "n_clusters: 100000"), "bodies[0].clustering.n_clusters", "clusters for only"),
    (BODY.replace("n_clusters: 4", "n_clusters: true"), "bodies[0].clustering.n_clusters", "integer"),
    (BODY.replace(", neighbor_radius: 0.2", ""), "bodies[0].clustering.neighbor_radius", "required"),
    (BODY.replace("neighbor_radius: 0.2", "neighbor_radius: 0.2, kernel: fcm"), "bodies[0].clustering.kernel", "one of"),
    (BODY.replace("    clustering: {n_clusters: 4, neighbor_radius: 0.2}\n", ""), "bodies[0].clustering", "required"),
    (BODY.replace("type: box", "type: cube"), "bodies[0].shape.type", "shape type"),
    (BODY.replace("size: [0.4, 0.4, 0.4]", "size: [0.4, 0.4]"), "bodies[0].shape.size", "3 numbers"),
    (BODY.replace("size: [0.4, 0.4, 0.4]", "size: [0.4, 0, 0.4]"), "bodies[0].shape.size[1]", "> 0"),
    ("bodies: [{shape: {type: shell, inner: 0.5, outer: 0.4}, spacing: 0.1, clustering: {n_clusters: 1, neighbor_radius: 1}}]",
     "bodies[0].shape", "must be < outer"),
    ("bodies: [{shape: {type: sphere, radius: 0.1}, spacing: 10, clustering: {n_clusters: 1, neighbor_radius: 1}}]",
     "bodies[0]", "no particle"),
    ("bodies: []\n", "bodies", "non-empty"),
    ("name: x\n", "bodies", "required"),
    ("bodies: [{name: empty, clustering: {n_clusters: 1, neighbor_radius: 1}}]\n", "bodies[0]", "exactly one of"),
    ("bodies: [{particles: nothing.txt, clustering: {n_clusters: 1, neighbor_radius: 1}}]\n",
     "bodies[0].particles", "not found"),
    ("bodies: [{mesh: nothing.obj, spacing: 0.1, clustering: {n_clusters: 1, neighbor_radius: 1}}]\n",
     "bodies[0].mesh", "not found"),
    (BODY + "    clusters_file: nothing.txt\n", "bodies[0].clusters_file", "not found"),
    (BODY + "    material: {solver.dt: 0.1}\n", "bodies[0].material.solver.dt", "per body"),
    (BODY + "    material: {material.yield: -1}\n", "bodies[0].material.material.yield", "below the minimum"),
    (BODY + "  - " + BODY.split("  - ")[1], "bodies[1].name", "duplicate name"),
    (BODY + "planes: [{normal: [0, 0, 0], offset: 1}]\n", "planes[0].normal", "normalised"),
    (BODY + "planes: [{normal: [0, 1, 0]}]\n", "planes[0].offset", "required"),
    (BODY + "planes: {normal: [0, 1, 0]}\n", "planes", "expected a list"),
    (BODY + "interactions: [{type: laser}]\n", "interactions[0].type", "one of"),
    (BODY + "interactions: [{type: moving_plane, normal: [1, 0, 0]}]\n", "interactions[0].offset", "required"),
    (BODY + "interactions: [{type: moving_plane, normal: [1, 0, 0], offset: 0, speed: 1}]\n",
     "interactions[0].speed", "unknown key"),
    (BODY + "interactions: [{type: moving_plane, normal: [1, 0, 0], offset: .nan}]\n", "interactions[0].offset", "NaN"),
    (BODY + "interactions: [{type: moving_plane, normal: [1, 0, 0], offset: 0, lifetime: -1}]\n",
     "interactions[0].lifetime", ">= 0"),
    (BODY + "interactions: [{type: projectile, start: [0, 0, 0], velocity: [0, .inf, 0], radius: 1}]\n",
     "interactions[0].velocity[1]", "finite"),
    (BODY + "planes: [{name: g, normal: [0, 1, 0], offset: 0}]\n"
     "interactions: [{type: constraint_plane, name: g, normal: [1, 0, 0], offset: 0}]\n",
     "interactions[0].name", "duplicate name"),
    (BODY + "initial_stretch: [1, 0, 1]\n", "initial_stretch[1]", "> 0"),
    ("bodies: [1, 2\n", "(file)", "invalid YAML"),
    ("- just\n- a list\n", "(file)", "expected a mapping"),
    ("", "(file)", "expected a mapping"),
]


@pytest.mark.parametrize("text, key, reason", ERROR_CASES, ids=[c[1] + ":" + c[2] for c in ERROR_CASES])
def test_validation_errors_name_file_and_key(tmp_path, text, key, reason):
    write_particle_file(tmp_path / "p.txt", [[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    path = _write(tmp_path, text)
    err = _error(path)
    assert str(err).startswith(f"{path}: {key}: "), str(err)
    assert reason in err.reason, str(err)
    assert isinstance(err, ValueError)


def test_file_errors(tmp_path):
    err = _error(tmp_path / "missing.yaml")
    assert str(err).startswith(f"{tmp_path / 'missing.yaml'}: (file): cannot read")
    (tmp_path / "dir.yaml").mkdir()
    assert "cannot read" in _error(tmp_path / "dir.yaml").reason
    (tmp_path / "bin.yaml").write_bytes(b"\xff\xfe\x00bodies")
    assert _error(tmp_path / "bin.yaml").key == "(file)"
    (tmp_path / "empty.txt").write_text("\n\n")
    err = _error(_write(tmp_path, "bodies: [{particles: empty.txt, clustering: {n_clusters: 1, neighbor_radius: 1}}]\n"))
    assert err.key == "bodies[0].particles" and "no particles" in err.reason
    (tmp_path / "nan.txt").write_text("0 0 0\n1 nan 0\n")
    err = _error(_write(tmp_path, "bodies: [{particles: nan.txt, clustering: {n_clusters: 1, neighbor_radius: 1}}]\n"))
    assert err.key == "bodies[0].particles" and "NaN" in err.reason
    write_test_mesh(tmp_path / "open.obj", "open")
    err = _error(_write(tmp_path, "bodies: [{mesh: open.obj, spacing: 0.1, clustering: {n_clusters: 1, neighbor_radius: 1}}]\n"))
    assert err.key == "bodies[0].mesh" and "watertight" in err.reason
    with pytest.raises(SceneError, match="unknown scene file type"):
        load_scene(tmp_path / "scene.toml")


def test_dispatch_yml_and_reference(tmp_path):
    s = load_scene(_write(tmp_path, BODY, name="s.yml"))
    assert s.bodies[0].name == "cube"
    write_particle_file(tmp_path / "p.txt", np.random.default_rng(0).random((8, 3)))
    (tmp_path / "r.json").write_text('{"particleFiles": ["p.txt"], "nClusters": 2}')
    assert load_scene(tmp_path / "r.json").particle_count == 8
    (tmp_path / "convergenceTest_9.txt").write_text('{"particleFiles": ["p.txt"]} // JSON in .txt')
    assert load_scene(str(tmp_path / "convergenceTest_9.txt")).particle_count == 8


# --------------------------------------------------------------------------------- fuzzing

_KEYS = ["name", "params", "bodies", "planes", "interactions", "initial_stretch", "shape", "type", "box",
         "sphere", "heart", "size", "radius", "spacing", "count", "mass", "clustering", "n_clusters",
         "neighbor_radius", "normal", "offset", "velocity", "moving_plane", "solver.dt", "particles",
         "mesh", "center", "material", "material.yield", "inner", "outer", "shell", "junk"]
_SCALARS = (st.none() | st.booleans() | st.integers(-3, 40) | st.sampled_from(_KEYS)
            | st.floats(-5, 5) | st.sampled_from([math.nan, math.inf, -math.inf, 0.05, 0.2]))
_DOCS = st.recursive(_SCALARS, lambda inner: st.lists(inner, max_size=4)
                     | st.dictionaries(st.sampled_from(_KEYS), inner, max_size=5), max_leaves=25)


def _only_scene_error(text: str) -> None:
    with tempfile.TemporaryDirectory() as d:
        path = Path(d) / "fuzz.yaml"
        path.write_text(text)
        try:
            load_scene(path)
        except SceneError:
            pass


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.dictionaries(st.sampled_from(_KEYS), _DOCS, max_size=6))
def test_garbage_documents_raise_only_scene_error(doc):
    _only_scene_error(yaml.safe_dump(doc))


@settings(max_examples=100, deadline=None)
@given(st.text(max_size=200))
def test_garbage_text_raises_only_scene_error(text):
    _only_scene_error(text)


@settings(max_examples=80, deadline=None)
@given(st.sampled_from([BODY]), st.integers(0, len(BODY) - 1), st.text(max_size=6))
def test_mutated_valid_scene_raises_only_scene_error(body, pos, junk):
    _only_scene_error(body[:pos] + junk + body[pos:])


def test_scene_total_particle_cap(tmp_path, monkeypatch):
    """The particle cap holds for the whole scene: a body that would take the scene past it is
    refused with the cap and what was left for it, before its slow sampling steps."""
    from csm_ros.scenes import yaml_scene
    one = load_scene(_write(tmp_path, BODY, "one.yaml")).particle_count
    monkeypatch.setattr(yaml_scene, "MAX_SCENE_PARTICLES", int(2.5 * one))
    two = BODY + BODY.replace("bodies:\n", "").replace("name: cube", "name: cube2")
    assert load_scene(_write(tmp_path, two, "two.yaml")).particle_count == 2 * one
    three = two + BODY.replace("bodies:\n", "").replace("name: cube", "name: cube3")
    with pytest.raises(SceneError) as err:
        load_scene(_write(tmp_path, three, "three.yaml"))
    msg = str(err.value)
    assert "bodies[2]" in msg and f"at most {int(2.5 * one)} particles" in msg and f"{int(0.5 * one)} are left" in msg
    counted = BODY.replace("spacing: 0.05", f"count: {3 * one}")
    with pytest.raises(SceneError, match=rf"bodies\[0\]\.count.*{3 * one} particles \(a scene holds at most"):
        load_scene(_write(tmp_path, counted, "counted.yaml"))


def test_a_scene_too_large_for_the_device_is_refused_before_clustering(tmp_path, monkeypatch):
    from csm_ros.solver import Simulation, scene_params
    from csm_ros.solver.data import model
    scene = load_scene(_write(tmp_path, BODY))
    monkeypatch.setattr(model, "available_memory", lambda device: 1_000_000)
    monkeypatch.setattr("csm_ros.solver.step.simulation.cluster_bodies",
                        lambda *a: pytest.fail("clustered before the memory check"))
    with pytest.raises(model.SceneTooLarge, match=f"{scene.particle_count} particles needs about .* GB on cpu"):
        Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu"}))


def test_available_memory_reads_the_host():
    from csm_ros.solver.data import model
    have = model.available_memory("cpu")
    assert have is None or 1e7 < have < 1e15
