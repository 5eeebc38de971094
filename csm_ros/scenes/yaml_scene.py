"""The csm_ros YAML scene format, validated strictly before anything runs.

Every problem (unknown key at any level, duplicate key, wrong type, NaN/Inf, non-positive mass,
empty body, missing or unreadable file, bad explicit clusters, parameter out of range) raises
`SceneError` naming the file and the key path, e.g. ``scene.yaml: bodies[0].mass: ...``.
Relative paths resolve against the directory of the scene file. Units are SI.

Schema (``*`` = required)::

    name: broken_heart             # default: the file name without suffix
    description: free text         # optional, ignored
    params:                        # dotted names of csm_ros.spec.params.PARAM_SPECS
      solver.dt: 0.0166667         #   (all but 'scene'), checked with validate_value
      material.stiffness: 0.8
    bodies:                        # * non-empty list
      - name: heart                # unique; default: shape type or file stem
        # * exactly one particle source:
        shape: {type: heart, size: [1.0, 0.9, 0.24], scale: 1.0}
        #   box / bar: {type: box, size*: [x, y, z]}     plate: {type: plate, size*: [x, y], thickness*}
        #   sphere: {type: sphere, radius*}             shell: {type: shell, inner*, outer*}
        #   heart: {type: heart, size: [x, y, z] (default [1, 0.9, 0.24]), scale: 1}
        # mesh: meshes/bunny.obj   # closed mesh trimesh reads (OBJ, STL, PLY, GLB, ...)
        # particles: bunny.txt     # text file, 'x y z' per particle
        spacing: 0.02              # shape/mesh only: mean particle spacing [m] ...
        # count: 20000             #   ... or the exact particle count (one of the two, *)
        seed: 0                    # sampling seed (default 0)
        scale: 1.0                 # mesh/particles only: uniform scale of the file's coordinates
        center: [0, 0, 0]          # translation added to every particle [m] (shapes are
                                   #   centred at the origin) (default 0)
        velocity: [0, 0, 0]        # initial velocity [m/s] (default 0)
        mass: 0.1                  # mass of every particle [kg], > 0 (default 0.1)
        clustering:                # * unless clusters_file is given; see ClusteringSpec
          n_clusters: 100          #   * int >= 1 (<= particle count for fuzzy / kmeans)
          neighbor_radius: 0.09    #   * [m] > 0
          kernel: invsq            #   invsq | box | poly6 | blend
          kernel_weight: 2.0       #   blend constant
          algorithm: fuzzy         #   fuzzy | kmeans | random
          blackhole: 1.0           #   >= 0
          max_iterations: 10000
          n_clusters_max: null     #   caps of the 1.25x retry loop (null: none)
          neighbor_radius_max: null
          seed: 0
        clusters_file: clusters.txt   # explicit clusters (csm_ros.scenes.cluster_file format)
        material:                  # per-body overrides: material.stiffness, damping, max_stretch,
                                   #   yield, flow_rate, hardening, fracture.toughness, .enabled
          material.yield: 0.0
    planes:                        # static half-spaces dot(normal, x) >= offset
      - {name: ground, normal: [0, 1, 0], offset: -1.0}   # normal normalised, offset / |normal|
    interactions:                  # see csm_ros.spec.interactions for every type's fields
      - {type: moving_plane, name: right_grip, normal: [1, 0, 0], offset: 0.4, velocity: 0.1}
    initial_stretch: [1, 1, 1]     # per-axis scale of the initial positions, each > 0

YAML ``.inf`` is accepted only where infinity is meaningful (``lifetime``, parameters whose
range is unbounded such as ``material.yield``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from csm_ros.spec.errors import WHOLE_FILE, SceneError
from csm_ros.spec.interactions import check_float, check_unit, check_vec3, is_number, validate_interaction
from csm_ros.spec.params import BODY_PARAMS, SPEC_BY_NAME, ParamError, validate_value
from csm_ros.spec.scene import BodySpec, ClusteringSpec, SceneSpec, StaticPlane
from . import sampling, shapes
from .cluster_file import read_cluster_file
from .particle_file import read_particle_file

#: Default particle mass [kg] (the reference default).
DEFAULT_MASS = 0.1
#: Largest particle count of a scene, all bodies together (each body is checked against what
#: the bodies before it left, before its slow sampling steps; the device's memory is checked
#: again when a simulation is built, `solver.model.check_memory`).
MAX_SCENE_PARTICLES = 4_000_000

KERNELS = ("invsq", "box", "poly6", "blend")
ALGORITHMS = ("fuzzy", "kmeans", "random")

_TOP_KEYS = ("name", "description", "params", "bodies", "planes", "interactions", "initial_stretch")
_BODY_KEYS = ("name", "shape", "mesh", "particles", "spacing", "count", "seed", "scale", "center",
              "velocity", "mass", "clustering", "clusters_file", "material")
_SOURCES = ("shape", "mesh", "particles")
_CLUSTERING_KEYS = ("n_clusters", "neighbor_radius", "kernel", "kernel_weight", "algorithm",
                    "blackhole", "max_iterations", "n_clusters_max", "neighbor_radius_max", "seed")
#: shape type -> {key: required}
_SHAPE_KEYS = {
    "box": {"size": True}, "bar": {"size": True},
    "plate": {"size": True, "thickness": True},
    "sphere": {"radius": True},
    "shell": {"inner": True, "outer": True},
    "heart": {"size": False, "scale": False},
}


def _over_budget(budget: int) -> str:
    return (f" (a scene holds at most {MAX_SCENE_PARTICLES} particles in all; "
            f"{max(budget, 0)} are left for this body)")


class _StrictLoader(yaml.SafeLoader):
    """Safe YAML loader that refuses duplicate keys."""


def _construct_mapping(loader: _StrictLoader, node: yaml.MappingNode, deep: bool = False):
    loader.flatten_mapping(node)
    out = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        try:
            hash(key)
        except TypeError:
            raise yaml.constructor.ConstructorError(
                None, None, f"unhashable key {key!r}", key_node.start_mark) from None
        if key in out:
            raise yaml.constructor.ConstructorError(
                None, None, f"duplicate key {key!r}", key_node.start_mark)
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


_StrictLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def load_yaml_scene(path: str | os.PathLike) -> SceneSpec:
    """Load and validate a YAML scene file (schema in the module docstring)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(path, WHOLE_FILE, f"cannot read scene file: {exc}") from None
    try:
        doc = yaml.load(text, Loader=_StrictLoader)  # noqa: S506 (SafeLoader subclass)
    except Exception as exc:  # YAMLError, but also ValueError/RecursionError on odd input
        raise SceneError(path, WHOLE_FILE, f"invalid YAML: {exc}") from None
    return scene_from_dict(doc, path)


def scene_from_dict(doc: Any, path: str | os.PathLike) -> SceneSpec:
    """Validate an already parsed scene document; `path` names it in errors and anchors
    relative paths."""
    path = Path(path)
    base = path.parent
    _check_keys(path, "", doc, _TOP_KEYS, required=("bodies",))
    name = doc.get("name", path.stem)
    if not isinstance(name, str) or not name:
        raise SceneError(path, "name", f"expected a non-empty string, got {name!r}")
    if "description" in doc and not isinstance(doc["description"], str):
        raise SceneError(path, "description", "expected a string")

    params = _params(path, "params", _or_empty(doc, "params", {}), allowed=None)

    bodies_doc = doc["bodies"]
    if not isinstance(bodies_doc, list) or not bodies_doc:
        raise SceneError(path, "bodies", "expected a non-empty list of bodies")
    bodies: list[BodySpec] = []
    total = 0
    for i, item in enumerate(bodies_doc):
        bodies.append(_body(path, base, f"bodies[{i}]", item, {b.name for b in bodies},
                            budget=MAX_SCENE_PARTICLES - total))
        total += len(bodies[-1].positions)

    used_names: set[str] = set()
    planes = []
    for i, item in enumerate(_list(path, "planes", _or_empty(doc, "planes", []))):
        key = f"planes[{i}]"
        _check_keys(path, key, item, ("name", "normal", "offset"), required=("normal", "offset"))
        normal, length = check_unit(path, f"{key}.normal", item["normal"])
        offset = check_float(path, f"{key}.offset", item["offset"]) / length
        pname = _unique_name(path, f"{key}.name", item.get("name"), f"plane_{i}", used_names)
        planes.append(StaticPlane(normal=normal, offset=offset, name=pname))

    interactions = []
    counts: dict[str, int] = {}
    for i, item in enumerate(_list(path, "interactions", _or_empty(doc, "interactions", []))):
        key = f"interactions[{i}]"
        spec = validate_interaction(path, key, item, "-")
        n = counts.get(spec["type"], 0)
        counts[spec["type"]] = n + 1
        spec["name"] = _unique_name(path, f"{key}.name", item.get("name"), f"{spec['type']}_{n}", used_names)
        interactions.append(spec)

    stretch = (1.0, 1.0, 1.0)
    if "initial_stretch" in doc:
        stretch = check_vec3(path, "initial_stretch", doc["initial_stretch"])
        for i, s in enumerate(stretch):
            if s <= 0.0:
                raise SceneError(path, f"initial_stretch[{i}]", f"must be > 0, got {s!r}")

    return SceneSpec(name=name, bodies=bodies, params=params, planes=planes,
                     interactions=interactions, initial_stretch=stretch, source=str(path))


# ---------------------------------------------------------------------------------------------
# helpers


def _or_empty(doc: dict, key: str, empty):
    """doc[key], with a missing key or an empty YAML value (null) read as `empty`."""
    value = doc.get(key)
    return empty if value is None else value


def _join(key: str, sub: Any) -> str:
    return f"{key}.{sub}" if key else str(sub)


def _check_keys(file, key: str, value: Any, allowed, required=()) -> None:
    if not isinstance(value, dict):
        raise SceneError(file, key or WHOLE_FILE, f"expected a mapping, got {type(value).__name__}")
    for k in value:
        if k not in allowed:
            raise SceneError(file, _join(key, k), f"unknown key (allowed: {', '.join(allowed)})")
    for k in required:
        if k not in value:
            raise SceneError(file, _join(key, k), "required key is missing")


def _list(file, key: str, value: Any) -> list:
    if not isinstance(value, list):
        raise SceneError(file, key, f"expected a list, got {type(value).__name__}")
    return value


def _unique_name(file, key: str, name: Any, default: str, used: set[str]) -> str:
    if name is None:
        name, n = default, 1
        while name in used:
            name, n = f"{default}_{n}", n + 1
    elif not isinstance(name, str) or not name:
        raise SceneError(file, key, f"expected a non-empty string, got {name!r}")
    elif name in used:
        raise SceneError(file, key, f"duplicate name {name!r}")
    used.add(name)
    return name


def _int(file, key: str, value: Any, low: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        if is_number(value) and math.isfinite(value) and float(value).is_integer():
            value = int(value)
        else:
            raise SceneError(file, key, f"expected an integer, got {value!r}")
    if value < low:
        raise SceneError(file, key, f"must be >= {low}, got {value}")
    return int(value)


def _params(file, key: str, value: Any, allowed=None) -> dict[str, Any]:
    if not isinstance(value, dict):
        raise SceneError(file, key, f"expected a mapping of dotted parameter names, got {value!r}")
    out = {}
    for name, v in value.items():
        pkey = f"{key}.{name}"
        if not isinstance(name, str) or name not in SPEC_BY_NAME or name == "scene":
            raise SceneError(file, pkey, "unknown parameter (see csm_ros.spec.params.PARAM_SPECS)")
        if allowed is not None and name not in allowed:
            raise SceneError(file, pkey, f"only {', '.join(allowed)} can be set per body")
        try:
            out[name] = validate_value(name, v)
        except ParamError as exc:
            raise SceneError(file, pkey, str(exc)) from None
        except OverflowError:  # an integer beyond the float range
            raise SceneError(file, pkey, f"{name}: not a finite number (an integer of "
                                         f"{len(str(abs(v))) if isinstance(v, int) else '?'} digits)") from None
    return out


def _resolve(base: Path, value: Any, file, key: str) -> Path:
    if not isinstance(value, str) or not value:
        raise SceneError(file, key, f"expected a file path, got {value!r}")
    p = Path(value).expanduser()
    p = p if p.is_absolute() else base / p
    if not p.is_file():
        raise SceneError(file, key, f"file not found: '{value}' (resolved to '{p}')")
    return p


def _body(file, base: Path, key: str, item: Any, used: set[str], budget: int = MAX_SCENE_PARTICLES) -> BodySpec:
    """One body of the scene; `budget`: the particles the scene has left for it."""
    _check_keys(file, key, item, _BODY_KEYS)
    sources = [s for s in _SOURCES if s in item]
    if len(sources) != 1:
        raise SceneError(file, key, f"give exactly one of {', '.join(_SOURCES)} (got {sources or 'none'})")
    source = sources[0]
    sampled = source in ("shape", "mesh")
    for k in ("spacing", "count", "seed"):
        if k in item and not sampled:
            raise SceneError(file, f"{key}.{k}", "only for shape or mesh bodies")
    if "scale" in item and source == "shape":
        raise SceneError(file, f"{key}.scale", "only for mesh or particles bodies (shapes have their own size)")
    if sampled and ("spacing" in item) == ("count" in item):
        raise SceneError(file, key, "give exactly one of spacing or count")
    seed = _int(file, f"{key}.seed", item.get("seed", 0), 0)
    spacing = count = None
    if "spacing" in item:
        spacing = check_float(file, f"{key}.spacing", item["spacing"], low=0.0, strict_low=True)
    if "count" in item:
        count = _int(file, f"{key}.count", item["count"], 1)
        if count > budget:
            raise SceneError(file, f"{key}.count", f"{count} particles{_over_budget(budget)}")
    scale = 1.0
    if "scale" in item:
        scale = check_float(file, f"{key}.scale", item["scale"], low=0.0, strict_low=True)
    center = check_vec3(file, f"{key}.center", item.get("center", [0.0, 0.0, 0.0]))
    velocity = check_vec3(file, f"{key}.velocity", item.get("velocity", [0.0, 0.0, 0.0]))
    mass = check_float(file, f"{key}.mass", item.get("mass", DEFAULT_MASS), low=0.0, strict_low=True)
    material = _params(file, f"{key}.material", _or_empty(item, "material", {}),
                       allowed=BODY_PARAMS)
    has_clusters_file = "clusters_file" in item
    clustering = ClusteringSpec()
    if "clustering" in item or not has_clusters_file:
        clustering = _clustering(file, f"{key}.clustering", item.get("clustering"))

    skey = f"{key}.{source}"
    if source == "shape":
        shape = _shape(file, skey, item["shape"])
        default_name = shape.name
        try:
            positions = sampling.sample_volume(shape.inside, shape.bounds_min, shape.bounds_max,
                                               spacing=spacing, count=count, seed=seed, max_count=budget)
        except sampling.TooManyParticles as exc:
            raise SceneError(file, key, f"{exc}{_over_budget(budget)}") from None
        except ValueError as exc:
            raise SceneError(file, key, f"cannot sample the shape: {exc}") from None
    elif source == "mesh":
        mesh_path = _resolve(base, item["mesh"], file, skey)
        default_name = mesh_path.stem
        try:
            positions = sampling.sample_mesh(mesh_path, spacing=None if spacing is None else spacing / scale,
                                             count=count, seed=seed, max_count=budget)
        except sampling.TooManyParticles as exc:
            raise SceneError(file, skey, f"'{item['mesh']}': {exc}{_over_budget(budget)}") from None
        except ValueError as exc:
            raise SceneError(file, skey, f"'{item['mesh']}': {exc}") from None
    else:
        particle_path = _resolve(base, item["particles"], file, skey)
        default_name = particle_path.stem
        positions = read_particle_file(particle_path, scene_file=file, key=skey)
    if len(positions) > budget:
        raise SceneError(file, skey, f"{len(positions)} particles{_over_budget(budget)}")
    with np.errstate(over="ignore", invalid="ignore"):
        positions = positions * scale + np.asarray(center)
    n = len(positions)
    if n == 0:
        raise SceneError(file, key, "empty body: no particles")
    if not np.all(np.isfinite(positions)):
        raise SceneError(file, key, "particle positions are not finite after scale and center")

    if clustering.algorithm != "random" and not has_clusters_file and clustering.n_clusters > n:
        raise SceneError(file, f"{key}.clustering.n_clusters",
                         f"{clustering.n_clusters} clusters for only {n} particles")
    clusters = None
    if has_clusters_file:
        cpath = _resolve(base, item["clusters_file"], file, f"{key}.clusters_file")
        clusters = read_cluster_file(cpath, n)

    name = _unique_name(file, f"{key}.name", item.get("name"), default_name, used)
    return BodySpec(name=name, positions=np.ascontiguousarray(positions, dtype=np.float64),
                    masses=np.full(n, mass), velocity=velocity, clustering=clustering,
                    clusters=clusters, material=material)


def _shape(file, key: str, value: Any) -> shapes.Shape:
    if not isinstance(value, dict) or not isinstance(value.get("type"), str) or value["type"] not in _SHAPE_KEYS:
        got = value.get("type") if isinstance(value, dict) else value
        raise SceneError(file, f"{key}.type" if isinstance(value, dict) else key,
                         f"expected a shape type, one of {', '.join(_SHAPE_KEYS)}, got {got!r}")
    kind = value["type"]
    fields = _SHAPE_KEYS[kind]
    _check_keys(file, key, value, ("type", *fields), required=[k for k, req in fields.items() if req])
    args: dict[str, Any] = {}
    for k in fields:
        if k not in value:
            continue
        fkey = f"{key}.{k}"
        v = value[k]
        if k == "size":
            n = 2 if kind == "plate" else 3
            if not isinstance(v, list) or len(v) != n:
                raise SceneError(file, fkey, f"expected a list of {n} numbers, got {v!r}")
            args[k] = [check_float(file, f"{fkey}[{i}]", x, low=0.0, strict_low=True) for i, x in enumerate(v)]
        elif k == "inner":
            args[k] = check_float(file, fkey, v, low=0.0)
        else:
            args[k] = check_float(file, fkey, v, low=0.0, strict_low=True)
    if kind == "shell" and args["inner"] >= args["outer"]:
        raise SceneError(file, key, f"inner ({args['inner']!r}) must be < outer ({args['outer']!r})")
    return shapes.SHAPES[kind](**args)


def _clustering(file, key: str, value: Any) -> ClusteringSpec:
    if value is None:
        raise SceneError(file, key, "required (or give clusters_file)")
    _check_keys(file, key, value, _CLUSTERING_KEYS, required=("n_clusters", "neighbor_radius"))
    kw: dict[str, Any] = {
        "n_clusters": _int(file, f"{key}.n_clusters", value["n_clusters"], 1),
        "neighbor_radius": check_float(file, f"{key}.neighbor_radius", value["neighbor_radius"],
                                       low=0.0, strict_low=True),
    }
    for k, choices in (("kernel", KERNELS), ("algorithm", ALGORITHMS)):
        if k in value:
            if value[k] not in choices:
                raise SceneError(file, f"{key}.{k}", f"expected one of {', '.join(choices)}, got {value[k]!r}")
            kw[k] = value[k]
    if "kernel_weight" in value:
        kw["kernel_weight"] = check_float(file, f"{key}.kernel_weight", value["kernel_weight"])
    if "blackhole" in value:
        kw["blackhole"] = check_float(file, f"{key}.blackhole", value["blackhole"], low=0.0)
    if "max_iterations" in value:
        kw["max_iterations"] = _int(file, f"{key}.max_iterations", value["max_iterations"], 1)
    if "seed" in value:
        kw["seed"] = _int(file, f"{key}.seed", value["seed"], 0)
    if value.get("n_clusters_max") is not None:
        kw["n_clusters_max"] = _int(file, f"{key}.n_clusters_max", value["n_clusters_max"], 1)
    if value.get("neighbor_radius_max") is not None:
        kw["neighbor_radius_max"] = check_float(file, f"{key}.neighbor_radius_max",
                                                value["neighbor_radius_max"], low=0.0, strict_low=True)
    return ClusteringSpec(**kw)
