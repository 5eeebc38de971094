"""Loader of the reference implementation's JSON scenes (ALGORITHM.md section 12).

Format quirks handled (ALGORITHM.md pitfall 18, decision 10): ``//`` and ``/* */`` comments
(not inside strings); duplicate keys, the last one wins (with a warning); ``"kernel weight"``
read as ``kernelWeight``; a one-element array where a number is expected is read as that number
(with a warning). Reference files are external data, so unknown keys only warn; values that
cannot be used (wrong type, NaN/Inf, non-positive mass, missing particle file) raise `SceneError`.

Paths in a scene are relative to the directory *containing* ``inputFiles/``; they are looked up
in the scene file's directory and then in each parent directory, the first existing file wins.

Semantics follow the reference, with the project's documented decisions: every dynamics
parameter is written to ``SceneSpec.params`` with the reference default when absent (so the
scene does not depend on csm_ros defaults); ``nu == 0`` turns plasticity off (flow rate 0);
fracture is on when ``toughness`` is given unless ``"fracture": "off"``; static-plane normals
are normalised and the offset divided by the same length (decision 7); kernel 4 (fcm) is not
offered and becomes invsq (with a warning). Keys without a solver parameter yet are kept in
``SceneSpec.extra``. `REFERENCE_KEYS` lists every accepted key and where it goes.
"""

from __future__ import annotations

import json
import math
import os
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from csm_ros.spec.errors import WHOLE_FILE, SceneError
from csm_ros.spec.interactions import check_unit, validate_interaction
from csm_ros.spec.params import ParamError, validate_value
from csm_ros.spec.scene import BodySpec, ClusteringSpec, SceneSpec, StaticPlane
from .particle_file import read_particle_file

INF = math.inf

#: Every top-level key of the reference format that is understood -> what it becomes.
REFERENCE_KEYS: dict[str, str] = {
    "particleFiles": "one body per file (clustered on its own)",
    "movingParticleFiles": "one body per {filename, scale=1, offset=0, velocity=0}",
    "mass": "BodySpec.masses: every particle [kg] (0.1)",
    "neighborRadius": "ClusteringSpec.neighbor_radius (0.1)",
    "nClusters": "ClusteringSpec.n_clusters (1)",
    "neighborRadiusMax": "ClusteringSpec.neighbor_radius_max (none)",
    "nClustersMax": "ClusteringSpec.n_clusters_max (none)",
    "clusterItersMax": "ClusteringSpec.max_iterations (10000)",
    "clusteringAlgorithm": "ClusteringSpec.algorithm: 0 fuzzy, 1 kmeans, 2 random (0)",
    "clusterKernel": "ClusteringSpec.kernel: 0 invsq, 1 box, 2 poly6, 3 blend, 4 fcm->invsq (0)",
    "kernelWeight": "ClusteringSpec.kernel_weight (2.0)",
    "kernel weight": "read as kernelWeight (kernelWeight wins if both are given)",
    "blackhole": "ClusteringSpec.blackhole (1.0)",
    "clusterOverlap": "extra.cluster_overlap (unused by the reference) (0.0)",
    "dt": "params solver.dt (1/60) and material.rate_step (the step its constants act per)",
    "numConstraintIters": "params solver.constraint_iterations (5)",
    "alpha": "params material.stiffness (1.0)",
    "omega": "params solver.relaxation (1.0)",
    "maxStretch": "params material.max_stretch (0.1)",
    "gamma": "params material.max_stretch; wins over maxStretch",
    "springDamping": "params material.damping (0.0)",
    "toughness": "params fracture.toughness (inf); given => fracture.enabled",
    "toughnessBoost": "params fracture.toughness_boost (0.0)",
    "toughnessFalloff": "params fracture.toughness_falloff (inf)",
    "yield": "params material.yield (0.0)",
    "nu": "params material.flow_rate (0.0: plasticity off)",
    "hardening": "params material.hardening (0.0)",
    "outlierThreshold": "params fracture.outlier_threshold (2.0)",
    "fracture": "\"off\" => params fracture.enabled false",
    "delayRepeatedFracture": "\"off\" => params fracture.delay_repeated false",
    "selfCollisions": "\"off\" => params contact.collisions false (also kept as extra.self_collisions)",
    "collisionRestitution": "extra.collision_restitution (0.5)",
    "collisionGeometryThreshold": "extra.collision_geometry_threshold (0.5)",
    "gravity": "params solver.gravity ([0,-9.81,0] if absent or not a 3-array)",
    "planes": "StaticPlane per [nx,ny,nz,d] (others skipped)",
    "movingPlanes": "interactions moving_plane {normal, offset, velocity, lifetime=inf}",
    "twistingPlanes": "interactions twisting_plane {normal, offset, angularVelocity, width, lifetime}",
    "tiltingPlanes": "interactions tilting_plane {normal, tilt, offset, angularVelocity, width, lifetime}",
    "constraintPlanes": "interactions constraint_plane {x}: holds particles with x < value",
    "projectiles": "interactions projectile {start, velocity, radius, momentumScale=0}",
    "cylinders": "interactions cylinder {normal, supportPoint, radius}",
    "initialStretch": "SceneSpec.initial_stretch ([1,1,1])",
    "clusterFpThreshold": "extra.cluster_fp_threshold (re-clustering, -1 off)",
    "clusterFadeIn": "extra.cluster_fade_in (30 steps)",
    "clusterFadeOut": "extra.cluster_fade_out (30 steps)",
    "minClusters": "extra.min_clusters (1)",
}

#: reference key -> (parameter, reference default). maxStretch/gamma, gravity, toughness and
#: the flags are handled separately.
_DYNAMICS = (
    ("dt", "solver.dt", 1.0 / 60.0),
    ("numConstraintIters", "solver.constraint_iterations", 5),
    ("omega", "solver.relaxation", 1.0),
    ("alpha", "material.stiffness", 1.0),
    ("springDamping", "material.damping", 0.0),
    ("yield", "material.yield", 0.0),
    ("hardening", "material.hardening", 0.0),
    ("toughnessBoost", "fracture.toughness_boost", 0.0),
    ("toughnessFalloff", "fracture.toughness_falloff", INF),
    ("outlierThreshold", "fracture.outlier_threshold", 2.0),
)
#: reference key -> (extra key, default, integer?)
_EXTRA = (
    ("collisionRestitution", "collision_restitution", 0.5, False),
    ("collisionGeometryThreshold", "collision_geometry_threshold", 0.5, False),
    ("clusterOverlap", "cluster_overlap", 0.0, False),
    ("clusterFpThreshold", "cluster_fp_threshold", -1.0, False),
    ("clusterFadeIn", "cluster_fade_in", 30, True),
    ("clusterFadeOut", "cluster_fade_out", 30, True),
    ("minClusters", "min_clusters", 1, True),
)
_KERNELS = {0: "invsq", 1: "box", 2: "poly6", 3: "blend"}
_ALGORITHMS = {0: "fuzzy", 1: "kmeans", 2: "random"}
DEFAULT_GRAVITY = (0.0, -9.81, 0.0)

#: obstacle list key -> (interaction type, {reference sub-key: (our field, kind)})
_OBSTACLES = {
    "movingPlanes": ("moving_plane", {"normal": ("normal", "vec3"), "offset": ("offset", "num"),
                                      "velocity": ("velocity", "num"), "lifetime": ("lifetime", "life")}),
    "twistingPlanes": ("twisting_plane", {"normal": ("normal", "vec3"), "offset": ("offset", "num"),
                                          "angularVelocity": ("angular_velocity", "num"),
                                          "width": ("width", "num"), "lifetime": ("lifetime", "life")}),
    "tiltingPlanes": ("tilting_plane", {"normal": ("normal", "vec3"), "tilt": ("tilt", "vec3"),
                                        "offset": ("offset", "num"),
                                        "angularVelocity": ("angular_velocity", "num"),
                                        "width": ("width", "num"), "lifetime": ("lifetime", "life")}),
    "constraintPlanes": ("constraint_plane", {"x": ("x", "num")}),
    "projectiles": ("projectile", {"start": ("start", "vec3"), "velocity": ("velocity", "vec3"),
                                   "radius": ("radius", "num"), "momentumScale": ("momentum_scale", "num")}),
    "cylinders": ("cylinder", {"normal": ("axis", "vec3"), "supportPoint": ("support_point", "vec3"),
                               "radius": ("radius", "num")}),
}

_COMMENT_OR_STRING = re.compile(r'"(?:\\.|[^"\\])*"|//[^\n]*|/\*.*?\*/', re.DOTALL)


def strip_json_comments(text: str) -> str:
    """Blank out ``//`` and ``/* */`` comments outside strings (newlines kept for line numbers)."""

    def repl(m: re.Match) -> str:
        s = m.group(0)
        return s if s.startswith('"') else re.sub(r"[^\n]", " ", s)

    return _COMMENT_OR_STRING.sub(repl, text)


def parse_reference_json(path: str | os.PathLike) -> dict[str, Any]:
    """The scene document of a reference JSON file (comments stripped, last duplicate wins)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8", errors="replace")
    except OSError as exc:
        raise SceneError(path, WHOLE_FILE, f"cannot read scene file: {exc.strerror or exc}") from None
    duplicates: list[str] = []

    def pairs(items):
        out = {}
        for k, v in items:
            if k in out:
                duplicates.append(k)
            out[k] = v
        return out

    try:
        doc = json.loads(strip_json_comments(text), object_pairs_hook=pairs)
    except (ValueError, RecursionError) as exc:
        raise SceneError(path, WHOLE_FILE, f"invalid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise SceneError(path, WHOLE_FILE, "expected a JSON object at the top level")
    for k in duplicates:
        warnings.warn(f"{path}: duplicate key '{k}': the last value is used", stacklevel=3)
    if "kernel weight" in doc:
        if "kernelWeight" not in doc:
            doc["kernelWeight"] = doc["kernel weight"]
        del doc["kernel weight"]
    return doc


class _Reader:
    """Typed access to the document with reference defaults; errors name the file and key."""

    def __init__(self, path: Path, doc: dict[str, Any]):
        self.path = path
        self.doc = doc

    def error(self, key: str, reason: str) -> SceneError:
        return SceneError(self.path, key, reason)

    def number(self, key: str, value: Any, *, allow_inf: bool = False) -> float:
        if isinstance(value, list) and len(value) == 1:
            warnings.warn(f"{self.path}: {key}: one-element array read as the number {value[0]!r}",
                          stacklevel=3)
            value = value[0]
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"expected a number, got {value!r}")
        try:
            v = float(value)
        except OverflowError:  # an integer beyond the float range
            raise self.error(key, f"must be finite, got an integer of {len(str(abs(value)))} digits") from None
        if math.isnan(v) or (math.isinf(v) and not (allow_inf and v > 0)):
            raise self.error(key, f"must be finite, got {v}")
        return v

    def integer(self, key: str, value: Any) -> int:
        v = self.number(key, value)
        if not v.is_integer():
            raise self.error(key, f"expected an integer, got {v!r}")
        return int(v)

    def vec3(self, key: str, value: Any) -> tuple[float, float, float]:
        if not isinstance(value, list) or len(value) != 3:
            raise self.error(key, f"expected an array of 3 numbers, got {value!r}")
        return tuple(self.number(f"{key}[{i}]", v) for i, v in enumerate(value))

    def get_number(self, key: str, default, *, integer: bool = False, allow_inf: bool = False):
        if key not in self.doc:
            return default
        return self.integer(key, self.doc[key]) if integer else self.number(
            key, self.doc[key], allow_inf=allow_inf)

    def flag(self, key: str) -> bool:
        """Reference on/off flag: on unless the value is the string "off" (or false)."""
        value = self.doc.get(key, "on")
        return not (value == "off" or value is False)


def load_reference_scene(path: str | os.PathLike) -> SceneSpec:
    """Load a reference JSON scene (``*.json`` or ``convergenceTest_N.txt``) into a `SceneSpec`."""
    path = Path(path)
    doc = parse_reference_json(path)
    for key in doc:
        if key not in REFERENCE_KEYS:
            warnings.warn(f"{path}: unknown key '{key}' ignored", stacklevel=2)
    r = _Reader(path, doc)

    clustering = _clustering(r)
    mass = r.get_number("mass", 0.1)
    if mass <= 0.0:
        raise r.error("mass", f"must be > 0, got {mass!r}")
    bodies = _bodies(r, clustering, mass)
    if not bodies:
        raise r.error("particleFiles", "the scene has no particles (particleFiles and "
                                       "movingParticleFiles are empty)")

    used: set[str] = set()
    planes = _planes(r, used)
    interactions = _interactions(r, used)

    stretch = (1.0, 1.0, 1.0)
    if "initialStretch" in doc:
        stretch = r.vec3("initialStretch", doc["initialStretch"])
        if min(stretch) <= 0.0:
            raise r.error("initialStretch", f"every component must be > 0, got {list(stretch)}")

    return SceneSpec(name=path.stem, bodies=bodies, params=_params(r), planes=planes,
                     interactions=interactions, initial_stretch=stretch, source=str(path),
                     extra=_extra(r))


def _clustering(r: _Reader) -> ClusteringSpec:
    algorithm = r.get_number("clusteringAlgorithm", 0, integer=True)
    if algorithm not in _ALGORITHMS:
        raise r.error("clusteringAlgorithm", f"expected 0 (fuzzy), 1 (kmeans) or 2 (random), got {algorithm}")
    kernel = r.get_number("clusterKernel", 0, integer=True)
    if kernel == 4:
        warnings.warn(f"{r.path}: clusterKernel 4 (fcm) is not offered (ALGORITHM.md decision 7); "
                      "using 0 (invsq)", stacklevel=3)
        kernel = 0
    if kernel not in _KERNELS:
        raise r.error("clusterKernel", f"expected 0..4, got {kernel}")
    spec = ClusteringSpec(
        n_clusters=r.get_number("nClusters", 1, integer=True),
        neighbor_radius=r.get_number("neighborRadius", 0.1),
        kernel=_KERNELS[kernel],
        kernel_weight=r.get_number("kernelWeight", 2.0),
        algorithm=_ALGORITHMS[algorithm],
        blackhole=r.get_number("blackhole", 1.0),
        max_iterations=r.get_number("clusterItersMax", 10000, integer=True),
        n_clusters_max=r.get_number("nClustersMax", None, integer=True),
        neighbor_radius_max=r.get_number("neighborRadiusMax", None),
    )
    for key, value in (("nClusters", spec.n_clusters), ("clusterItersMax", spec.max_iterations),
                       ("nClustersMax", spec.n_clusters_max)):
        if value is not None and value < 1:
            raise r.error(key, f"must be >= 1, got {value}")
    for key, value in (("neighborRadius", spec.neighbor_radius), ("neighborRadiusMax", spec.neighbor_radius_max)):
        if value is not None and value <= 0.0:
            raise r.error(key, f"must be > 0, got {value!r}")
    if spec.blackhole < 0.0:
        raise r.error("blackhole", f"must be >= 0, got {spec.blackhole!r}")
    return spec


def find_data_file(scene: Path, name: str) -> Path | None:
    """`name` relative to the scene's directory or the nearest parent directory holding it."""
    p = Path(name)
    if p.is_absolute():
        return p if p.is_file() else None
    for base in [scene.parent, *scene.parent.parents]:
        if (base / p).is_file():
            return base / p
    return None


def _particles(r: _Reader, key: str, name: Any) -> tuple[np.ndarray, str]:
    if not isinstance(name, str) or not name:
        raise r.error(key, f"expected a file name, got {name!r}")
    found = find_data_file(r.path, name)
    if found is None:
        raise r.error(key, f"particle file not found: '{name}' (looked in the scene's directory "
                           "and its parents)")
    return read_particle_file(found, scene_file=r.path, key=key), Path(name).stem


def _bodies(r: _Reader, clustering: ClusteringSpec, mass: float) -> list[BodySpec]:
    entries = []  # (key, positions, stem, velocity)
    files = r.doc.get("particleFiles", [])
    if not isinstance(files, list):
        raise r.error("particleFiles", f"expected an array of file names, got {files!r}")
    for i, name in enumerate(files):
        key = f"particleFiles[{i}]"
        positions, stem = _particles(r, key, name)
        entries.append((key, positions, stem, (0.0, 0.0, 0.0)))
    moving = r.doc.get("movingParticleFiles", [])
    if not isinstance(moving, list):
        raise r.error("movingParticleFiles", f"expected an array of objects, got {moving!r}")
    for i, item in enumerate(moving):
        key = f"movingParticleFiles[{i}]"
        if not isinstance(item, dict) or "filename" not in item:
            raise r.error(key, "expected an object with a 'filename'")
        for sub in item:
            if sub not in ("filename", "scale", "offset", "velocity"):
                warnings.warn(f"{r.path}: {key}: unknown key '{sub}' ignored", stacklevel=3)
        positions, stem = _particles(r, f"{key}.filename", item["filename"])
        scale = r.number(f"{key}.scale", item.get("scale", 1.0))
        offset = r.vec3(f"{key}.offset", item.get("offset", [0.0, 0.0, 0.0]))
        velocity = r.vec3(f"{key}.velocity", item.get("velocity", [0.0, 0.0, 0.0]))
        entries.append((key, scale * positions + np.asarray(offset), stem, velocity))

    bodies: list[BodySpec] = []
    names: set[str] = set()
    for key, positions, stem, velocity in entries:
        if clustering.algorithm != "random" and clustering.n_clusters > len(positions):
            raise r.error("nClusters", f"{clustering.n_clusters} clusters for only {len(positions)} "
                                       f"particles in {key}")
        name, n = stem, 1
        while name in names:
            name, n = f"{stem}_{n}", n + 1
        names.add(name)
        bodies.append(BodySpec(
            name=name, positions=np.ascontiguousarray(positions, dtype=np.float64),
            masses=np.full(len(positions), mass), velocity=velocity,
            clustering=ClusteringSpec(**vars(clustering)),
        ))
    return bodies


def _params(r: _Reader) -> dict[str, Any]:
    values: dict[str, tuple[str, Any]] = {}  # param -> (reference key, value)
    for key, name, default in _DYNAMICS:
        values[name] = (key, r.get_number(key, default, integer=isinstance(default, int),
                                          allow_inf=default == INF or key == "yield"))
    # the reference applies every per-step constant (alpha, damping, nu, hardening) per its dt
    values["material.rate_step"] = ("dt", values["solver.dt"][1])
    stretch_key = "gamma" if "gamma" in r.doc else "maxStretch"
    values["material.max_stretch"] = (stretch_key, r.get_number(stretch_key, 0.1))
    values["material.flow_rate"] = ("nu", r.get_number("nu", 0.0))  # nu == 0: plasticity off
    has_toughness = "toughness" in r.doc
    values["fracture.toughness"] = ("toughness", r.get_number("toughness", INF, allow_inf=True))
    values["fracture.enabled"] = ("fracture", has_toughness and r.flag("fracture"))
    values["fracture.delay_repeated"] = ("delayRepeatedFracture", r.flag("delayRepeatedFracture"))
    gravity = DEFAULT_GRAVITY
    if "gravity" in r.doc:
        g = r.doc["gravity"]
        if isinstance(g, list) and len(g) == 3:
            gravity = r.vec3("gravity", g)
        else:
            warnings.warn(f"{r.path}: gravity {g!r} is not a 3-array; using {list(DEFAULT_GRAVITY)}",
                          stacklevel=3)
    values["solver.gravity"] = ("gravity", gravity)
    # Reference contact response: normal velocity removed, the rest scaled by 0.4.
    values["contact.friction"] = ("planes", 0.6)
    values["contact.restitution"] = ("planes", 0.0)
    values["contact.collisions"] = ("selfCollisions", r.flag("selfCollisions"))
    out = {}
    for name, (key, value) in values.items():
        try:
            out[name] = validate_value(name, value)
        except ParamError as exc:
            raise r.error(key, f"not usable as {exc}") from None
    return out


def _extra(r: _Reader) -> dict[str, Any]:
    extra: dict[str, Any] = {"self_collisions": r.flag("selfCollisions")}
    for key, name, default, integer in _EXTRA:
        extra[name] = r.get_number(key, default, integer=integer)
    return extra


def _planes(r: _Reader, used: set[str]) -> list[StaticPlane]:
    items = r.doc.get("planes", [])
    if not isinstance(items, list):
        warnings.warn(f"{r.path}: planes is not an array; ignored", stacklevel=3)
        return []
    planes = []
    for i, item in enumerate(items):
        key = f"planes[{i}]"
        if not isinstance(item, list) or len(item) != 4:
            warnings.warn(f"{r.path}: {key}: {item!r} is not [nx, ny, nz, d]; skipped", stacklevel=3)
            continue
        values = [r.number(f"{key}[{j}]", v) for j, v in enumerate(item)]
        normal, length = check_unit(r.path, key, values[:3])
        name = f"plane_{len(planes)}"
        used.add(name)
        planes.append(StaticPlane(normal=normal, offset=values[3] / length, name=name))
    return planes


def _interactions(r: _Reader, used: set[str]) -> list[dict[str, Any]]:
    out = []
    for list_key, (kind, fields) in _OBSTACLES.items():
        items = r.doc.get(list_key, [])
        if not isinstance(items, list):
            raise r.error(list_key, f"expected an array of objects, got {items!r}")
        for i, item in enumerate(items):
            key = f"{list_key}[{i}]"
            if not isinstance(item, dict):
                raise r.error(key, f"expected an object, got {item!r}")
            for sub in item:
                if sub not in fields:
                    warnings.warn(f"{r.path}: {key}: unknown key '{sub}' ignored", stacklevel=3)
            spec: dict[str, Any] = {"type": kind}
            for sub, (field, fkind) in fields.items():
                skey = f"{key}.{sub}"
                if fkind == "vec3":  # missing vectors read as 0, like the reference
                    value = r.vec3(skey, item.get(sub, [0.0, 0.0, 0.0]))
                    if field in ("normal", "tilt", "axis"):
                        check_unit(r.path, skey, list(value))
                elif fkind == "life":
                    value = r.number(skey, item.get(sub, INF), allow_inf=True)
                else:  # missing numbers read as 0
                    value = r.number(skey, item.get(sub, 0.0))
                spec[field] = value
            if kind == "constraint_plane":  # x < value  <=>  dot((-1,0,0), r) > -value
                x = spec.pop("x")
                spec.update(normal=(-1.0, 0.0, 0.0), offset=-x)
            name = f"{kind}_{sum(1 for s in out if s['type'] == kind)}"
            used.add(name)
            spec["name"] = name
            try:
                out.append(validate_interaction(r.path, key, spec, name))
            except SceneError as exc:  # name the file's key, not the field it was read into
                file_key = {f"{key}.{field}": f"{key}.{sub}" for sub, (field, _) in fields.items()}
                if kind == "constraint_plane":  # (x became the plane's offset)
                    file_key = {f"{key}.offset": f"{key}.x", f"{key}.normal": f"{key}.x"}
                own = next((k for k in file_key if exc.key == k or exc.key.startswith(k + "[")), None)
                if own is None:
                    raise
                raise SceneError(exc.file, file_key[own] + exc.key[len(own):], exc.reason) from None
    return out
