"""Property-based fuzzing of the scene loaders (hypothesis).

Property, for every loader (YAML scenes, reference JSON scenes, explicit-cluster files, particle
files): the result is a valid `SceneSpec` / `ClusterSet` / position array, or a `SceneError`
whose key names the offending entry. Never another exception type, never a hang (every load is
timed).

Documents are generated valid and then mutated at one random place (wrong type, NaN/Inf, huge or
zero numbers, negative counts, unknown keys, missing keys, unknown shape and interaction types),
so most examples reach deep into the validation instead of failing at the first key.
"""

from __future__ import annotations

import json
import math
import os
import re
import time
import warnings
from pathlib import Path

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st

from csm_ros.scenes import SceneError, SceneSpec, load_scene
from csm_ros.scenes.cluster_file import read_cluster_file
from csm_ros.scenes.particle_file import read_particle_file, write_particle_file
from csm_ros.spec.errors import WHOLE_FILE
from csm_ros.spec.interactions import INTERACTION_FIELDS
from csm_ros.spec.params import PARAM_SPECS
from csm_ros.spec.scene import ClusterSet

try:  # parameters a body may override (per-body materials)
    from csm_ros.spec.params import BODY_PARAMS
except ImportError:
    BODY_PARAMS = tuple(s.name for s in PARAM_SPECS if s.name.startswith(("material.", "fracture.")))

#: A single load must finish well within this [s] (the bodies generated here are tiny).
LOAD_SECONDS = 10.0
#: Particles in the particle file the generated scenes point to.
FILE_PARTICLES = 24

FUZZ = settings(max_examples=int(os.environ.get("CSM_FUZZ_EXAMPLES", 120)), deadline=None)

# Values that break loaders: wrong types, non-finite, extreme magnitudes, big integers that
# float() cannot convert, empty containers.
JUNK = st.one_of(
    st.sampled_from([None, True, False, "", "x", "nan", "inf", [], {}, [1], [1, 2], [1, 2, 3, 4],
                     [math.nan, 0, 0], [0, 0, 0], {"a": 1}, math.nan, math.inf, -math.inf, 0, -1, 0.0,
                     -0.0, 1e-320, -1e-300, 1e308, -1e308, 10**400, -(10**400), 2**63, 2**64 + 1,
                     "\u00e9\u2603", [[1, 2, 3]]]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.integers(min_value=-(10**30), max_value=10**30),
    st.text(max_size=6),
)
#: Numbers only (range mutations: the key reported may be a neighbour, e.g. too few particles
#: for n_clusters after a spacing change).
NUMBERS = st.one_of(
    st.sampled_from([0, -1, 1, 0.0, -1e-9, 1e-9, 1e-300, 1e6, 1e30, 1e308, 10**400, 3]),
    st.floats(min_value=-1e6, max_value=1e6, allow_nan=False),
)

KEY_PART = re.compile(r"\[\d+\]|[^.\[\]]+")


def _parts(key: str) -> list[str]:
    return KEY_PART.findall(key)


def _related(a: str, b: str) -> bool:
    """One key path is a prefix of the other (component-wise)."""
    pa, pb = _parts(a), _parts(b)
    n = min(len(pa), len(pb))
    return pa[:n] == pb[:n]


def _key_of(path: tuple) -> str:
    out = ""
    for p in path:
        if isinstance(p, int):
            out += f"[{p}]"
        else:
            out = f"{out}.{p}" if out else str(p)
    return out


def _timed(fn, *args):
    start = time.monotonic()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            return fn(*args), None
        except SceneError as exc:
            return None, exc
        finally:
            assert time.monotonic() - start < LOAD_SECONDS, f"load took {time.monotonic() - start:.1f} s"


def _check_error(exc: SceneError, file: Path) -> None:
    assert isinstance(exc, SceneError)
    assert exc.key and exc.reason, repr(exc)
    assert str(exc).startswith(f"{exc.file}: {exc.key}: "), str(exc)
    assert Path(exc.file).name == file.name or exc.file == str(file), str(exc)


# -------------------------------------------------------------------------------------------------
# document generation and mutation

def _floats(lo, hi):
    return st.floats(min_value=lo, max_value=hi, allow_nan=False, allow_infinity=False)


def _vec3(lo=-2.0, hi=2.0):
    return st.lists(_floats(lo, hi), min_size=3, max_size=3)


_UNIT = st.sampled_from([[1, 0, 0], [0, 1, 0], [0, 0, -1], [1, 1, 0], [0.3, -2.0, 0.5]])


@st.composite
def param_values(draw, specs=PARAM_SPECS):
    """A few valid in-range parameter values (dotted names)."""
    out = {}
    for spec in draw(st.lists(st.sampled_from([s for s in specs if s.name not in ("scene", "solver.device")]),
                              max_size=4, unique_by=lambda s: s.name)):
        if spec.kind == "bool":
            v = draw(st.booleans())
        elif spec.kind == "str":
            v = draw(st.sampled_from(spec.choices)) if spec.choices else ("" if spec.name == "colliders" else "map")
        elif spec.kind == "int":
            v = draw(st.integers(int(spec.low), int(min(spec.high, spec.low + 50))))
        elif spec.kind == "vec3":
            v = draw(st.lists(_floats(spec.low, spec.high), min_size=3, max_size=3))
        elif spec.kind == "quat":
            v = draw(st.lists(_floats(spec.low, spec.high), min_size=4, max_size=4).filter(
                lambda q: sum(x * x for x in q) > 1e-6))
        else:
            hi = spec.high if math.isfinite(spec.high) else spec.low + 10.0
            v = draw(_floats(spec.low, hi))
        out[spec.name] = v
    return out


@st.composite
def interaction_doc(draw):
    kind = draw(st.sampled_from(sorted(INTERACTION_FIELDS)))
    doc = {"type": kind}
    for field, (fkind, default) in INTERACTION_FIELDS[kind].items():
        if default is not None and draw(st.booleans()):
            continue
        if fkind == "point" and draw(st.booleans()):
            continue  # optional point (e.g. the centre of a twisting plane)
        if fkind == "unit":
            doc[field] = draw(_UNIT)
        elif fkind in ("vec3", "point"):
            doc[field] = draw(_vec3())
        elif fkind == "float":
            doc[field] = draw(_floats(-2, 2))
        elif fkind == "nonneg":
            doc[field] = draw(_floats(0, 2))
        else:
            doc[field] = draw(st.one_of(_floats(0, 10), st.just(math.inf)))
    return doc


#: Valid shapes hold at least about 3 spacings (<= 0.07 m) per direction, so every valid document
#: has more particles than its n_clusters (<= 3); a 0.109 m bar at 0.0625 m spacing made only 2.
SHAPES = {
    "box": lambda d: {"size": d(st.lists(_floats(0.2, 0.3), min_size=3, max_size=3))},
    "bar": lambda d: {"size": d(st.lists(_floats(0.2, 0.3), min_size=3, max_size=3))},
    "plate": lambda d: {"size": d(st.lists(_floats(0.2, 0.3), min_size=2, max_size=2)),
                        "thickness": d(_floats(0.1, 0.2))},
    "sphere": lambda d: {"radius": d(_floats(0.1, 0.15))},
    "shell": lambda d: {"inner": d(_floats(0.0, 0.05)), "outer": d(_floats(0.12, 0.16))},
    "heart": lambda d: {"scale": d(_floats(0.5, 0.7))},
}


@st.composite
def body_doc(draw, index):
    source = draw(st.sampled_from(["shape", "shape", "particles"]))
    body = {"name": f"b{index}"}
    if source == "shape":
        kind = draw(st.sampled_from(sorted(SHAPES)))
        body["shape"] = {"type": kind, **SHAPES[kind](draw)}
        body["spacing"] = draw(_floats(0.05, 0.07))
        if draw(st.booleans()):
            body["seed"] = draw(st.integers(0, 5))
    else:
        body["particles"] = "points.txt"
        if draw(st.booleans()):
            body["scale"] = draw(_floats(0.5, 2.0))
    if source == "particles" and draw(st.booleans()):
        body["clusters_file"] = draw(st.sampled_from(["clusters.txt", "clusters.json"]))
    else:
        clustering = {"n_clusters": draw(st.integers(1, 3)), "neighbor_radius": draw(_floats(0.05, 0.3))}
        for k, strat in (("kernel", st.sampled_from(["invsq", "box", "poly6", "blend"])),
                         ("algorithm", st.sampled_from(["fuzzy", "kmeans", "random"])),
                         ("seed", st.integers(0, 3)), ("blackhole", _floats(0, 2)),
                         ("n_clusters_max", st.integers(3, 8))):
            if draw(st.booleans()):
                clustering[k] = draw(strat)
        body["clustering"] = clustering
    for k, strat in (("center", _vec3()), ("velocity", _vec3()), ("mass", _floats(1e-3, 1.0))):
        if draw(st.booleans()):
            body[k] = draw(strat)
    if draw(st.booleans()):
        body["material"] = draw(param_values([s for s in PARAM_SPECS if s.name in BODY_PARAMS]))
    return body


@st.composite
def yaml_scene_doc(draw):
    doc = {"name": "fuzz"}
    doc["bodies"] = [draw(body_doc(i)) for i in range(draw(st.integers(1, 2)))]
    if draw(st.booleans()):
        doc["params"] = draw(param_values())
    if draw(st.booleans()):
        doc["planes"] = [{"name": "ground", "normal": draw(_UNIT), "offset": draw(_floats(-2, 0))}]
    if draw(st.booleans()):
        doc["interactions"] = draw(st.lists(interaction_doc(), max_size=3))
    if draw(st.booleans()):
        doc["initial_stretch"] = draw(st.lists(_floats(0.5, 1.5), min_size=3, max_size=3))
    return doc


def _paths(doc, prefix=()):
    """Every (path, container) inside a document."""
    out = []
    items = doc.items() if isinstance(doc, dict) else enumerate(doc) if isinstance(doc, list) else ()
    for k, v in items:
        out.append(prefix + (k,))
        out.extend(_paths(v, prefix + (k,)))
    return out


def _get(doc, path):
    for p in path:
        doc = doc[p]
    return doc


@st.composite
def mutated(draw, base):
    """(document, mutated key path or None, kind) with one mutation applied to a copy of `base`."""
    doc = json.loads(json.dumps(base))  # deep copy (the generated docs are JSON-safe)
    kind = draw(st.sampled_from(["junk", "number", "delete", "unknown_key", "junk", "number", "none"]))
    if kind == "none":
        return doc, None, kind
    paths = _paths(doc)
    if kind == "unknown_key":
        dict_paths = [()] + [p for p in paths if isinstance(_get(doc, p), dict)]
        where = draw(st.sampled_from(dict_paths))
        name = "zz_" + draw(st.text("abcdefgh_.", min_size=1, max_size=6))
        _get(doc, where)[name] = draw(JUNK)
        return doc, where + (name,), kind
    path = draw(st.sampled_from(paths))
    parent = _get(doc, path[:-1])
    if kind == "delete":
        if isinstance(parent, list):
            del parent[path[-1]]
            return doc, path[:-1], kind  # a shorter list: the error is about the list
        del parent[path[-1]]
        return doc, path, kind
    parent[path[-1]] = draw(JUNK if kind == "junk" else NUMBERS)
    return doc, path, kind


def _expect_related(exc: SceneError, path, kind, file: Path) -> None:
    _check_error(exc, file)
    if path is None:
        raise AssertionError(f"an unmutated generated document was refused: {exc}")
    key = _key_of(path)
    if kind == "number" or kind == "delete":  # the effect may surface at a neighbour of the body
        anchor = _key_of(path[:2]) if path and path[0] == "bodies" else key
        assert _related(exc.key, anchor) or _related(exc.key, key), (key, str(exc))
    else:
        assert _related(exc.key, key), (key, str(exc))


# -------------------------------------------------------------------------------------------------
# fixtures: a scene directory with a particle file and matching cluster files


@pytest.fixture(scope="module")
def scene_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("fuzz_scenes")
    pts = np.random.default_rng(0).uniform(-0.2, 0.2, (FILE_PARTICLES, 3))
    write_particle_file(d / "points.txt", pts)
    half = FILE_PARTICLES // 2
    lines = ["csm_clusters 1", f"particles {FILE_PARTICLES}", f"cluster {half + 2}"]
    lines += [f"{i} 1.0" for i in range(half + 2)]
    lines += [f"cluster {FILE_PARTICLES - half}"] + [f"{i} 0.5" for i in range(half, FILE_PARTICLES)]
    (d / "clusters.txt").write_text("\n".join(lines) + "\n")
    (d / "clusters.json").write_text(json.dumps({"clusters": [
        {"particles": list(range(half + 2)), "weights": [1.0] * (half + 2)},
        {"particles": list(range(half, FILE_PARTICLES)), "weights": [0.5] * (FILE_PARTICLES - half)}]}))
    return d


def _check_scene(spec: SceneSpec) -> None:
    assert isinstance(spec, SceneSpec) and spec.bodies
    for body in spec.bodies:
        assert body.positions.ndim == 2 and body.positions.shape[1] == 3 and len(body.positions)
        assert np.all(np.isfinite(body.positions))
        assert np.all(body.masses > 0) and np.all(np.isfinite(body.masses))
        assert all(math.isfinite(v) for v in body.velocity)
    for plane in spec.planes:
        assert abs(math.hypot(*plane.normal) - 1.0) < 1e-9 and math.isfinite(plane.offset)
    for item in spec.interactions:
        assert item["type"] in INTERACTION_FIELDS and item["name"]
    assert all(s > 0 and math.isfinite(s) for s in spec.initial_stretch)


# -------------------------------------------------------------------------------------------------
# YAML scenes


def _dump_yaml(doc) -> str:
    import yaml

    return yaml.safe_dump(doc, sort_keys=False, allow_unicode=True)


@FUZZ
@given(data=st.data())
def test_yaml_scene_fuzz(scene_dir, data):
    base = data.draw(yaml_scene_doc(), label="valid document")
    doc, path, kind = data.draw(mutated(base), label="mutation")
    file = scene_dir / "scene.yaml"
    file.write_text(_dump_yaml(doc), encoding="utf-8")
    spec, exc = _timed(load_scene, file)
    event(f"{kind}: {'loaded' if exc is None else 'SceneError'}")
    if exc is None:
        _check_scene(spec)
    else:
        _expect_related(exc, path, kind, file)


@settings(max_examples=150, deadline=None)
@given(text=st.one_of(st.text(max_size=200), st.binary(max_size=200).map(lambda b: b.decode("latin-1")),
                      st.sampled_from(["", "bodies:", "bodies: []", "bodies: [1]", "[1, 2]", "a: b: c", "{a: 1, a: 2}",
                                       "bodies: !!python/object:os.system {}", "&a [*a]", "bodies: [{shape: 1}]",
                                       "x: 1e400", "bodies: [{particles: /dev/null, clusters_file: 3}]",
                                       "? [1, 2]\n: 3\n", "bodies:\n  - " * 50,
                                       "params: {solver.dt: 1" + "0" * 400 + "}\nbodies: [1]",
                                       "params: {solver.gravity: [1" + "0" * 400 + ", 0, 0]}\nbodies: [1]"])))
def test_yaml_scene_arbitrary_text(scene_dir, text):
    file = scene_dir / "text.yaml"
    file.write_bytes(text.encode("utf-8", errors="surrogatepass"))
    spec, exc = _timed(load_scene, file)
    if exc is None:
        _check_scene(spec)
    else:
        _check_error(exc, file)


def test_yaml_scene_invalid_utf8(scene_dir):
    file = scene_dir / "bad.yaml"
    file.write_bytes(b"name: \xff\xfe\x00bodies")
    _, exc = _timed(load_scene, file)
    assert exc is not None and exc.key == WHOLE_FILE


# -------------------------------------------------------------------------------------------------
# reference JSON scenes


@st.composite
def reference_doc(draw):
    doc = {"particleFiles": ["points.txt"]}
    optional = {
        "mass": _floats(1e-3, 1), "neighborRadius": _floats(0.05, 0.3), "nClusters": st.integers(1, 4),
        "clusterKernel": st.integers(0, 4), "clusteringAlgorithm": st.integers(0, 2),
        "kernelWeight": _floats(0, 4), "blackhole": _floats(0, 2), "dt": _floats(1e-3, 0.05),
        "numConstraintIters": st.integers(0, 10), "alpha": _floats(0, 1), "omega": _floats(0.1, 1),
        "maxStretch": _floats(0, 1), "springDamping": _floats(0, 1), "toughness": _floats(0, 1),
        "yield": _floats(0, 1), "nu": _floats(0, 5), "hardening": _floats(0, 1),
        "gravity": _vec3(-10, 10), "initialStretch": st.lists(_floats(0.5, 1.5), min_size=3, max_size=3),
        "fracture": st.sampled_from(["on", "off"]), "selfCollisions": st.sampled_from(["on", "off"]),
        "minClusters": st.integers(1, 5),
        "planes": st.lists(st.tuples(_UNIT, _floats(-2, 2)).map(lambda t: [*t[0], t[1]]), max_size=2),
        "movingPlanes": st.lists(st.fixed_dictionaries(
            {"normal": _UNIT, "offset": _floats(-1, 1), "velocity": _floats(-1, 1)}), max_size=2),
        "projectiles": st.lists(st.fixed_dictionaries(
            {"start": _vec3(), "velocity": _vec3(-10, 10), "radius": _floats(0, 1),
             "momentumScale": _floats(0, 1)}), max_size=2),
        "constraintPlanes": st.lists(st.fixed_dictionaries({"x": _floats(-1, 1)}), max_size=1),
        "cylinders": st.lists(st.fixed_dictionaries(
            {"normal": _UNIT, "supportPoint": _vec3(), "radius": _floats(0, 1)}), max_size=1),
        "twistingPlanes": st.lists(st.fixed_dictionaries(
            {"normal": _UNIT, "offset": _floats(-1, 1), "angularVelocity": _floats(-5, 5),
             "width": _floats(0, 0.1)}), max_size=1),
    }
    for key in draw(st.lists(st.sampled_from(sorted(optional)), max_size=8, unique=True)):
        doc[key] = draw(optional[key])
    if draw(st.booleans()):
        doc["movingParticleFiles"] = [{"filename": "points.txt", "offset": draw(_vec3()),
                                       "velocity": draw(_vec3()), "scale": draw(_floats(0.5, 2))}]
    return doc


@st.composite
def reference_text(draw, doc):
    """Reference-style JSON text: random comments, duplicate keys (the last one is the real value)
    and numbers as one-element arrays."""
    def value(v):
        if isinstance(v, dict):
            return obj(v)
        if isinstance(v, list):
            return "[" + ", ".join(value(x) for x in v) + "]"
        text = json.dumps(v)
        if isinstance(v, (int, float)) and not isinstance(v, bool) and draw(st.integers(0, 9)) == 0:
            text = f"[{text}]"
        return text

    def obj(d):
        parts = []
        for k, v in d.items():
            if draw(st.integers(0, 7)) == 0:  # an earlier duplicate with junk: the last wins
                parts.append(f"{json.dumps(k)}: {json.dumps(draw(JUNK.filter(_json_safe)))}")
            comment = draw(st.sampled_from(["", "", "", " // note \"quoted\"\n", " /* block\n */ "]))
            parts.append(f"{comment}{json.dumps(k)}: {value(v)}")
        return "{" + ",\n".join(parts) + "}"

    return "// reference scene\n" + obj(doc) + "\n/* end */\n"


def _json_safe(v) -> bool:
    try:
        json.dumps(v)
        return True
    except (ValueError, TypeError):
        return False


@FUZZ
@given(data=st.data())
def test_reference_json_fuzz(scene_dir, data):
    base = data.draw(reference_doc(), label="valid document")
    doc, path, kind = data.draw(mutated(base), label="mutation")
    text = data.draw(reference_text(doc), label="text")
    file = scene_dir / "scene.json"
    file.write_text(text, encoding="utf-8")
    spec, exc = _timed(load_scene, file)
    event(f"{kind}: {'loaded' if exc is None else 'SceneError'}")
    if exc is None:
        _check_scene(spec)
    else:
        _check_error(exc, file)
        assert path is not None, f"an unmutated generated document was refused: {exc}"
        # reference errors name the reference key; a mutation of a particle count or file may
        # surface as nClusters (too few particles for the clusters)
        assert _related(exc.key, _key_of(path)) or exc.key == "nClusters", (_key_of(path), str(exc))


@settings(max_examples=150, deadline=None)
@given(text=st.one_of(
    st.text(max_size=200),
    st.sampled_from(["", "{}", "[]", "1", "null", '{"particleFiles": "points.txt"}', '{"particleFiles": [1]}',
                     '{"particleFiles": ["points.txt"], "nClusters": [[3]]}', '{"a": 1, "a": 2}',
                     '{"particleFiles": ["points.txt"], "mass": 1' + "0" * 400 + "}",
                     '{"particleFiles": ["points.txt"], "dt": NaN}', '{"particleFiles": ["points.txt"], "nClusters": 1e400}',
                     "[" * 5000 + "]" * 5000, '{"x": "/* not a comment */"} // c', "/* unterminated",
                     '{"particleFiles": ["points.txt"], "movingPlanes": [{"normal": [0, 0, 0]}]}',
                     '{"particleFiles": ["points.txt"], "gravity": [1, 2]}',
                     '{"particleFiles": ["points.txt"], "planes": [[0, 0, 0, 1]]}'])))
def test_reference_json_arbitrary_text(scene_dir, text):
    file = scene_dir / "text.json"
    file.write_text(text, encoding="utf-8", errors="surrogatepass")
    spec, exc = _timed(load_scene, file)
    if exc is None:
        _check_scene(spec)
    else:
        _check_error(exc, file)


# -------------------------------------------------------------------------------------------------
# explicit-cluster files


def _check_clusters(cs: ClusterSet, n: int) -> None:
    assert cs.cluster_count >= 1
    assert cs.offsets[0] == 0 and cs.offsets[-1] == len(cs.particles) == len(cs.weights)
    assert np.all(np.diff(cs.offsets) > 0)
    assert cs.particles.min() >= 0 and cs.particles.max() < n
    assert np.all(np.isfinite(cs.weights)) and np.all(cs.weights > 0)
    assert len(np.unique(cs.particles)) == n


@st.composite
def cluster_lists(draw, n):
    """Valid clusters over n particles: a random cover, each cluster with distinct members."""
    k = draw(st.integers(1, 4))
    clusters = [[] for _ in range(k)]
    for i in range(n):
        for c in draw(st.lists(st.integers(0, k - 1), min_size=1, max_size=2, unique=True)):
            clusters[c].append(i)
    return [(c, [draw(_floats(1e-6, 10)) for _ in c]) for c in clusters if c]


TOKENS = st.one_of(st.sampled_from(["0", "-1", "1e3", "nan", "inf", "-inf", "0.0", "1" * 30, "-" + "9" * 25,
                                    "cluster", "particles", "csm_clusters", "x", "#", "1.5", "0x10", "1_0",
                                    "1e999", "\u0661", ""]),
                   st.text(max_size=4))


@settings(max_examples=200, deadline=None)
@given(data=st.data(), n=st.integers(1, 12))
def test_cluster_text_file_fuzz(scene_dir, data, n):
    clusters = data.draw(cluster_lists(n))
    lines = ["csm_clusters 1"]
    if data.draw(st.booleans()):
        lines.append(f"particles {n}")
    for idx, w in clusters:
        lines.append(f"cluster {len(idx)}")
        lines += [f"{i} {x!r}" for i, x in zip(idx, w)]
    mutate = data.draw(st.sampled_from(["none", "token", "token", "drop_line", "add_line", "dup_line"]))
    if mutate != "none":
        at = data.draw(st.integers(0, len(lines) - 1))
        if mutate == "token":
            tokens = lines[at].split()
            tokens[data.draw(st.integers(0, len(tokens) - 1))] = data.draw(TOKENS)
            lines[at] = " ".join(tokens)
        elif mutate == "drop_line":
            del lines[at]
        elif mutate == "add_line":
            lines.insert(at, " ".join(data.draw(st.lists(TOKENS, max_size=3))))
        else:
            lines.insert(at, lines[at])
    file = scene_dir / "fuzz_clusters.txt"
    file.write_text("\n".join(lines) + "\n", encoding="utf-8", errors="surrogatepass")
    cs, exc = _timed(read_cluster_file, file, n)
    if exc is None:
        _check_clusters(cs, n)
    else:
        _check_error(exc, file)
        assert mutate != "none", f"a valid cluster file was refused: {exc}"


@settings(max_examples=200, deadline=None)
@given(data=st.data(), n=st.integers(1, 12))
def test_cluster_json_file_fuzz(scene_dir, data, n):
    doc = {"clusters": [{"particles": idx, "weights": w} for idx, w in data.draw(cluster_lists(n))]}
    for k, v in (("format", "csm_clusters"), ("version", 1), ("particles", n)):
        if data.draw(st.booleans()):
            doc[k] = v
    doc, path, kind = data.draw(mutated(doc))
    file = scene_dir / "fuzz_clusters.json"
    file.write_text(json.dumps(doc), encoding="utf-8")
    cs, exc = _timed(read_cluster_file, file, n)
    if exc is None:
        _check_clusters(cs, n)
    else:
        _check_error(exc, file)
        assert path is not None, f"a valid cluster file was refused: {exc}"
        # errors name the top-level key or the cluster (clusters[c]), or the whole cover
        assert _related(exc.key, _key_of(path[:2])) or exc.key in ("clusters", "particles", "format"), \
            (_key_of(path), str(exc))


@settings(max_examples=100, deadline=None)
@given(text=st.text(max_size=200))
def test_cluster_file_arbitrary_text(scene_dir, text):
    for name in ("any.txt", "any.json"):
        file = scene_dir / name
        file.write_text(text, encoding="utf-8", errors="surrogatepass")
        cs, exc = _timed(read_cluster_file, file, 5)
        if exc is None:
            _check_clusters(cs, 5)
        else:
            _check_error(exc, file)


# -------------------------------------------------------------------------------------------------
# particle files


@settings(max_examples=200, deadline=None)
@given(tokens=st.lists(st.one_of(TOKENS, st.floats().map(repr), st.integers().map(str)), max_size=40),
       sep=st.sampled_from([" ", "\n", "\t", "  \n"]))
def test_particle_file_fuzz(scene_dir, tokens, sep):
    file = scene_dir / "fuzz_points.txt"
    file.write_text(sep.join(tokens), encoding="utf-8", errors="surrogatepass")
    pts, exc = _timed(read_particle_file, file)
    if exc is None:
        assert pts.ndim == 2 and pts.shape[1] == 3 and len(pts) >= 1
        assert pts.dtype == np.float64 and np.all(np.isfinite(pts))
    else:
        _check_error(exc, file)


@settings(max_examples=60, deadline=None)
@given(blob=st.binary(max_size=300))
def test_particle_file_binary(scene_dir, blob):
    file = scene_dir / "fuzz_points.bin"
    file.write_bytes(blob)
    pts, exc = _timed(read_particle_file, file)
    if exc is None:
        assert np.all(np.isfinite(pts)) and pts.shape[1] == 3
    else:
        _check_error(exc, file)


# -------------------------------------------------------------------------------------------------
# regressions: inputs the fuzzers found that once escaped as TypeError / OverflowError

HUGE = "1" + "0" * 400
_BOX = "bodies: [{shape: {type: box, size: [0.2, 0.2, 0.2]}, spacing: 0.05, clustering: {n_clusters: 1, neighbor_radius: 0.2}%s}]"


@pytest.mark.parametrize("suffix, text, key", [
    (".yaml", _BOX.replace("type: box", "type: []") % "", "bodies[0].shape.type"),
    (".yaml", _BOX.replace("type: box", "type: {a: 1}") % "", "bodies[0].shape.type"),
    (".yaml", f"params: {{solver.dt: {HUGE}}}\nbodies: [1]", "params.solver.dt"),
    (".yaml", _BOX % f", mass: {HUGE}", "bodies[0].mass"),
    (".yaml", _BOX % "" + f"\ninteractions: [{{type: moving_plane, normal: [0, 1, 0], offset: -{HUGE}}}]",
     "interactions[0].offset"),
    (".json", f'{{"particleFiles": ["points.txt"], "mass": {HUGE}}}', "mass"),
    (".json", f'{{"particleFiles": [], "movingParticleFiles": [{{"filename": "points.txt", "offset": [{HUGE}, 0, 0]}}]}}',
     "movingParticleFiles[0].offset[0]"),
])
def test_scene_regressions(scene_dir, suffix, text, key):
    file = scene_dir / f"regression{suffix}"
    file.write_text(text, encoding="utf-8")
    _, exc = _timed(load_scene, file)
    assert exc is not None and exc.key == key, exc


@pytest.mark.parametrize("name, text, key", [
    ("c.json", f'{{"clusters": [{{"particles": [0], "weights": [{HUGE}]}}]}}', "clusters[0].weights"),
    ("c.json", '{"clusters": [{"particles": [%s], "weights": [1]}]}' % ("9" * 30), "clusters[0]"),
    ("c.txt", "csm_clusters 1\ncluster 1\n%s 1.0\n" % ("-" + "9" * 25), "cluster 0 (line 2)"),
])
def test_cluster_file_regressions(scene_dir, name, text, key):
    file = scene_dir / name
    file.write_text(text, encoding="utf-8")
    _, exc = _timed(read_cluster_file, file, 1)
    assert exc is not None and exc.key == key, exc
