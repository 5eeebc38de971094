"""Schema of collider interactions (``type: collider`` in a scene's ``interactions`` list, on the
node's ``interaction`` topic and in the ``colliders`` parameter).

=============  ===============================================================================
field          meaning (default; ``*`` required)
=============  ===============================================================================
shape*         ``sphere``, ``capsule``, ``box``, ``cylinder`` (or a shape_msgs/SolidPrimitive
               type code: 1 box, 2 sphere, 3 cylinder; 4 cone and 5 prism are refused) or ``mesh``
dimensions*    SolidPrimitive dimensions [m]: box [x, y, z] full lengths; sphere [radius];
               cylinder [height, radius] (axis z); capsule [height between the cap centres,
               radius] (axis z); not for a mesh
mesh           shape mesh: a closed triangle mesh file trimesh reads (OBJ, STL, PLY, ...;
               relative to the scene file), in the collider frame [m] ...
vertices,      ... or its vertices [[x, y, z], ...] [m] and triangles [[i, j, k], ...] (the
triangles      fields of a shape_msgs/Mesh; its message form is taken too: vertices
               [{x:, y:, z:}, ...], triangles [{vertex_indices: [i, j, k]}, ...])
scale          shape mesh: uniform scale of the vertices (1)
position       initial origin of the collider frame in the simulation frame ((0, 0, 0)) [m]
orientation    initial orientation, quaternion x y z w ((0, 0, 0, 1))
frame_id       the collider's frame, the wrench's frame_id (the collider's name); with
               pose_source tf, the TF frame it follows
pose_source    where its poses come from: ``topic`` (``<collider>/pose``) or ``tf`` (its
               frame_id looked up in the simulation frame, where tf2_ros is importable) (topic)
parent_frame   the frame pose samples must be given in ("": the node's output.frame_id)
grasp          hold the particles it touches (false)
friction       fraction of the tangential velocity removed on contact (0.6) [1]
restitution    normal restitution (0) [1]
max_future     pose stamps further than this ahead of the simulated time are refused (1) [s]
=============  ===============================================================================
"""

from __future__ import annotations

import math
from typing import Any

from csm_ros.spec.errors import SceneError
from csm_ros.spec.interactions import check_float, check_vec3

SHAPE_DIMENSIONS = {"box": 3, "sphere": 1, "cylinder": 2, "capsule": 2}
SOLID_PRIMITIVE_TYPES = {1: "box", 2: "sphere", 3: "cylinder"}
#: SolidPrimitive types that are not supported, with why.
UNSUPPORTED_PRIMITIVES = {4: "CONE (not a collider shape: give it as a mesh)",
                          5: "PRISM (not a collider shape: give it as a mesh)"}
POSE_SOURCES = ("topic", "tf")
FIELDS = ("shape", "dimensions", "position", "orientation", "frame_id", "parent_frame", "pose_source", "grasp",
          "friction", "restitution", "max_future", "mesh", "vertices", "triangles", "scale")
#: Most triangles of a mesh collider.
MAX_TRIANGLES = 200_000
#: Largest collider dimension or coordinate [m].
MAX_SIZE = 1.0e4


def validate_collider(file, key: str, item: dict, default_name: str) -> dict[str, Any]:
    """Check one collider mapping and return its canonical dict (module docstring)."""
    for k in item:
        if k not in FIELDS and k not in ("type", "name"):
            raise SceneError(file, f"{key}.{k}", f"unknown key for collider (allowed: name, {', '.join(FIELDS)})")
    name = item.get("name", default_name)
    if not isinstance(name, str) or not name or "/" in name or " " in name:
        raise SceneError(file, f"{key}.name", f"expected a non-empty name without '/' or spaces, got {name!r}")
    shape = item.get("shape")
    if isinstance(shape, int) and not isinstance(shape, bool):
        if shape in UNSUPPORTED_PRIMITIVES:
            raise SceneError(file, f"{key}.shape", f"SolidPrimitive type {shape} is {UNSUPPORTED_PRIMITIVES[shape]}; "
                                                   "supported: 1 BOX, 2 SPHERE, 3 CYLINDER")
        shape = SOLID_PRIMITIVE_TYPES.get(shape, shape)
    if not isinstance(shape, str) or (shape not in SHAPE_DIMENSIONS and shape != "mesh"):
        raise SceneError(file, f"{key}.shape", f"expected one of {', '.join(SHAPE_DIMENSIONS)}, mesh (or "
                                               f"SolidPrimitive type 1, 2, 3), got {item.get('shape')!r}")
    mesh_keys = [k for k in ("mesh", "vertices", "triangles", "scale") if k in item]
    if shape == "mesh":
        if "dimensions" in item:
            raise SceneError(file, f"{key}.dimensions", "not for a mesh (its size is its vertices')")
        vertices, triangles = _mesh(file, key, item)
        dims = ()
    else:
        if mesh_keys:
            raise SceneError(file, f"{key}.{mesh_keys[0]}", f"only for shape mesh, not {shape}")
        vertices = triangles = None
        dims = item.get("dimensions")
        n = SHAPE_DIMENSIONS[shape]
        if not isinstance(dims, (list, tuple)) or len(dims) != n:
            raise SceneError(file, f"{key}.dimensions", f"a {shape} needs {n} dimension(s), got {dims!r}")
        dims = tuple(check_float(file, f"{key}.dimensions[{i}]", d, low=0.0, strict_low=True)
                     for i, d in enumerate(dims))
        if max(dims) > MAX_SIZE:
            raise SceneError(file, f"{key}.dimensions", f"must be <= {MAX_SIZE:g} m, got {list(dims)}")
    position = check_vec3(file, f"{key}.position", item.get("position", (0.0, 0.0, 0.0)))
    if max(abs(c) for c in position) > 1.0e6:
        raise SceneError(file, f"{key}.position", f"|value| must be <= 1e6 m, got {list(position)}")
    q = item.get("orientation", (0.0, 0.0, 0.0, 1.0))
    if not isinstance(q, (list, tuple)) or len(q) != 4:
        raise SceneError(file, f"{key}.orientation", f"expected a quaternion [x, y, z, w], got {q!r}")
    q = tuple(check_float(file, f"{key}.orientation[{i}]", c) for i, c in enumerate(q))
    norm = math.sqrt(sum(c * c for c in q))
    if not 1e-6 < norm < 1e6:
        raise SceneError(file, f"{key}.orientation", f"cannot be normalised (norm {norm:g})")
    out: dict[str, Any] = {"type": "collider", "name": name, "shape": shape, "dimensions": dims,
                           "position": position, "orientation": tuple(c / norm for c in q)}
    for field in ("frame_id", "parent_frame"):
        value = item.get(field, "")
        if not isinstance(value, str):
            raise SceneError(file, f"{key}.{field}", f"expected a string, got {value!r}")
        out[field] = value
    grasp = item.get("grasp", False)
    if not isinstance(grasp, bool):
        raise SceneError(file, f"{key}.grasp", f"expected true or false, got {grasp!r}")
    out["grasp"] = grasp
    source = item.get("pose_source", "topic")
    if source not in POSE_SOURCES:
        raise SceneError(file, f"{key}.pose_source", f"expected one of {', '.join(POSE_SOURCES)}, got {source!r}")
    out["pose_source"] = source
    out["friction"] = check_float(file, f"{key}.friction", item.get("friction", 0.6), low=0.0)
    out["restitution"] = check_float(file, f"{key}.restitution", item.get("restitution", 0.0), low=0.0)
    for field in ("friction", "restitution"):
        if out[field] > 1.0:
            raise SceneError(file, f"{key}.{field}", f"must be <= 1, got {out[field]!r}")
    out["max_future"] = check_float(file, f"{key}.max_future", item.get("max_future", 1.0), low=0.0)
    if vertices is not None:
        out["vertices"], out["triangles"] = vertices, triangles
    return out


def _mesh(file, key: str, item: dict):
    """(vertices [V, 3] float64, triangles [T, 3] int64) of a mesh collider, checked closed."""
    import numpy as np
    import trimesh

    scale = check_float(file, f"{key}.scale", item.get("scale", 1.0), low=0.0, strict_low=True)
    if "mesh" in item:
        if "vertices" in item or "triangles" in item:
            raise SceneError(file, f"{key}.mesh", "give a mesh file or vertices and triangles, not both")
        name = item["mesh"]
        if not isinstance(name, str) or not name:
            raise SceneError(file, f"{key}.mesh", f"expected a file name, got {name!r}")
        from pathlib import Path

        path = Path(name)
        if not path.is_absolute() and file is not None and str(file) != "<scene>":
            path = Path(file).parent / path
        try:
            mesh = trimesh.load(str(path), force="mesh")
        except Exception as exc:  # noqa: BLE001 - trimesh raises many kinds
            raise SceneError(file, f"{key}.mesh", f"cannot read {path}: {exc}") from None
    else:
        if "vertices" not in item or "triangles" not in item:
            raise SceneError(file, f"{key}.mesh", "shape mesh needs a mesh file or vertices and triangles")
        try:
            v = np.asarray([_point(p) for p in item["vertices"]], np.float64).reshape(-1, 3)
            t = np.asarray([_triangle(k) for k in item["triangles"]], np.int64).reshape(-1, 3)
        except (TypeError, ValueError, KeyError):
            raise SceneError(file, f"{key}.vertices", "expected [[x, y, z], ...] and [[i, j, k], ...]") from None
        if not np.isfinite(v).all():
            raise SceneError(file, f"{key}.vertices", "must be finite")
        if len(t) and (t.min() < 0 or t.max() >= len(v)):
            raise SceneError(file, f"{key}.triangles", f"indices must be in [0, {len(v) - 1}]")
        mesh = trimesh.Trimesh(v, t, process=True)
    if len(mesh.faces) == 0 or len(mesh.faces) > MAX_TRIANGLES:
        raise SceneError(file, f"{key}.mesh", f"needs 1 to {MAX_TRIANGLES} triangles, got {len(mesh.faces)}")
    if not mesh.is_watertight or not mesh.is_winding_consistent:
        raise SceneError(file, f"{key}.mesh", "must be a closed, consistently wound triangle mesh (inside and "
                                              "outside are told apart by its winding)")
    if mesh.volume < 0.0:
        mesh.invert()
    v = np.asarray(mesh.vertices, np.float64) * scale
    if np.abs(v).max() > MAX_SIZE:
        raise SceneError(file, f"{key}.mesh", f"vertices must lie within {MAX_SIZE:g} m of the collider origin")
    return v, np.asarray(mesh.faces, np.int64)


def _point(p):
    """[x, y, z] of a vertex: a list, or a geometry_msgs/Point mapping {x:, y:, z:}."""
    return [p["x"], p["y"], p["z"]] if isinstance(p, dict) else p


def _triangle(k):
    """[i, j, k] of a triangle: a list, or a shape_msgs/MeshTriangle mapping {vertex_indices: [...]}."""
    return k["vertex_indices"] if isinstance(k, dict) else k


def colliders_from_text(text: str) -> list[dict]:
    """The collider specs of a YAML list of collider mappings (the node's ``colliders``
    parameter; ``type`` may be left out). Raises SceneError with the reason."""
    import yaml

    if not text.strip():
        return []
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise SceneError(None, "colliders", f"not valid YAML: {str(exc).splitlines()[0]}") from None
    if not isinstance(doc, list):
        raise SceneError(None, "colliders", f"expected a list of collider mappings, got {type(doc).__name__}")
    out = []
    for i, item in enumerate(doc):
        if not isinstance(item, dict):
            raise SceneError(None, f"colliders[{i}]", f"expected a mapping, got {item!r}")
        item = {k: v for k, v in item.items() if k != "type" or v != "collider"}
        out.append(validate_collider(None, f"colliders[{i}]", item, f"collider_{i}"))
    names = [c["name"] for c in out]
    if len(set(names)) != len(names):
        raise SceneError(None, "colliders", f"names must be unique, got {names}")
    return out
