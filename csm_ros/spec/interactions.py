"""Schema of scripted interactions (the dicts in `SceneSpec.interactions`).

Each interaction is a dict with ``type``, a scene-unique ``name`` and the fields below (SI units;
vectors are tuples of 3 floats). Both scene loaders validate through `validate_interaction`, so
the interactions stage sees one canonical form:

* plane-like types (``moving_plane``, ``twisting_plane``, ``tilting_plane``, ``constraint_plane``)
  hold the particles whose rest position r satisfies ``dot(normal, r) > offset``. ``normal`` is
  stored as a unit vector and ``offset`` divided by the length of the normal as given, so the
  held set is the one the file describes.

=================  ==========================================================================
type               fields (default; ``*`` required)
=================  ==========================================================================
moving_plane       normal*, offset* [m], velocity (0) [m/s] along normal, lifetime (inf) [s]
twisting_plane     normal*, offset* [m], angular_velocity (0) [rad/s] about normal, width (0)
                   [m], lifetime (inf) [s], center (offset * normal) [m]: a point on the axis
tilting_plane      normal*, tilt* (unit rotation axis), offset* [m], angular_velocity (0)
                   [rad/s], width (0) [m], lifetime (inf) [s], center (offset * normal) [m]
constraint_plane   normal*, offset* [m] (held particles are clamped at their rest position)
barrier_plane      point* [m], normal* (into the allowed side), velocity ((0,0,0)) [m/s]
projectile         start* [m], velocity* [m/s] (vec3), radius* (>= 0) [m], momentum_scale (0)
cylinder           axis* (unit), support_point* [m], radius* (>= 0) [m] (infinite cylinder)
collider           shape*, dimensions* [m], position, orientation, grasp ...: a kinematic
                   shape on a frame, see `csm_ros.spec.colliders`
=================  ==========================================================================
"""

from __future__ import annotations

import math
from typing import Any

from csm_ros.spec.errors import SceneError

# field kinds: "unit" (vec3, normalised), "vec3", "float", "nonneg" (float >= 0),
# "lifetime" (float >= 0, inf allowed), "point" (optional vec3, default None)
_PLANE = {"normal": ("unit", None), "offset": ("float", None)}

#: type -> {field: (kind, default or None when required)}
INTERACTION_FIELDS: dict[str, dict[str, tuple[str, Any]]] = {
    "moving_plane": {**_PLANE, "velocity": ("float", 0.0), "lifetime": ("lifetime", math.inf)},
    "twisting_plane": {**_PLANE, "angular_velocity": ("float", 0.0), "width": ("nonneg", 0.0),
                       "lifetime": ("lifetime", math.inf), "center": ("point", None)},
    "tilting_plane": {**_PLANE, "tilt": ("unit", None), "angular_velocity": ("float", 0.0),
                      "width": ("nonneg", 0.0), "lifetime": ("lifetime", math.inf), "center": ("point", None)},
    "constraint_plane": dict(_PLANE),
    "projectile": {"start": ("vec3", None), "velocity": ("vec3", None), "radius": ("nonneg", None),
                   "momentum_scale": ("nonneg", 0.0)},
    "cylinder": {"axis": ("unit", None), "support_point": ("vec3", None), "radius": ("nonneg", None)},
    "barrier_plane": {"point": ("vec3", None), "normal": ("unit", None), "velocity": ("vec3", (0.0, 0.0, 0.0))},
}

_PLANE_TYPES = ("moving_plane", "twisting_plane", "tilting_plane", "constraint_plane")


def is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def check_float(file, key: str, value: Any, *, low: float | None = None, strict_low: bool = False,
                allow_inf: bool = False) -> float:
    """A finite number (or +inf when `allow_inf`) >= `low` (> `low` when `strict_low`)."""
    if not is_number(value):
        raise SceneError(file, key, f"expected a number, got {value!r}")
    try:
        v = float(value)
    except OverflowError:  # an integer beyond the float range
        raise SceneError(file, key, f"must be finite, got an integer of {len(str(abs(value)))} digits") from None
    if math.isnan(v):
        raise SceneError(file, key, "NaN is not allowed")
    if math.isinf(v) and not (allow_inf and v > 0):
        raise SceneError(file, key, f"must be finite, got {v}")
    if low is not None and (v <= low if strict_low else v < low):
        raise SceneError(file, key, f"must be {'>' if strict_low else '>='} {low:g}, got {v!r}")
    return v


def check_vec3(file, key: str, value: Any) -> tuple[float, float, float]:
    """Three finite numbers."""
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise SceneError(file, key, f"expected a list of 3 numbers, got {value!r}")
    return tuple(check_float(file, f"{key}[{i}]", v) for i, v in enumerate(value))


def check_unit(file, key: str, value: Any) -> tuple[tuple[float, float, float], float]:
    """A normalisable vec3 -> (unit vector, original length)."""
    v = check_vec3(file, key, value)
    length = math.sqrt(sum(c * c for c in v))
    if not math.isfinite(length) or length < 1e-12:
        raise SceneError(file, key, f"cannot be normalised (length {length:g})")
    return tuple(c / length for c in v), length


#: Largest magnitude of an interaction's coordinates, speeds and sizes (SI units): the device
#: computes in float32, whose range such values could overflow inside the kernels.
MAX_MAGNITUDE = 1.0e6


def _bounded(file, key: str, value):
    values = value if isinstance(value, tuple) else (value,)
    if any(math.isfinite(v) and abs(v) > MAX_MAGNITUDE for v in values):
        raise SceneError(file, key, f"|value| must be <= {MAX_MAGNITUDE:g} (SI units), got {value!r}")
    return value


def validate_interaction(file, key: str, item: Any, default_name: str) -> dict[str, Any]:
    """Check one interaction mapping and return its canonical dict (see the module docstring)."""
    if not isinstance(item, dict):
        raise SceneError(file, key, f"expected a mapping with a 'type', got {item!r}")
    kind = item.get("type")
    if kind == "collider":  # a kinematic shape on a frame (`colliders.py`)
        from csm_ros.spec.colliders import validate_collider

        return validate_collider(file, key, item, default_name)
    if not isinstance(kind, str) or kind not in INTERACTION_FIELDS:
        raise SceneError(file, f"{key}.type",
                         f"expected one of {', '.join(INTERACTION_FIELDS)}, collider, got {kind!r}")
    fields = INTERACTION_FIELDS[kind]
    for k in item:
        if k not in fields and k not in ("type", "name"):
            raise SceneError(file, f"{key}.{k}",
                             f"unknown key for {kind} (allowed: name, {', '.join(fields)})")
    name = item.get("name", default_name)
    if not isinstance(name, str) or not name:
        raise SceneError(file, f"{key}.name", f"expected a non-empty string, got {name!r}")
    out: dict[str, Any] = {"type": kind, "name": name}
    scale = 1.0
    for field, (fkind, default) in fields.items():
        fkey = f"{key}.{field}"
        if field not in item or (fkind == "point" and item[field] is None):
            if fkind == "point":  # (None, as a validated spec holds it: the default point)
                out[field] = None
                continue
            if default is None:
                raise SceneError(file, fkey, f"required for {kind}")
            out[field] = default
            continue
        value = item[field]
        if fkind == "unit":
            out[field], length = check_unit(file, fkey, value)
            if field == "normal":
                scale = length
        elif fkind in ("vec3", "point"):
            out[field] = _bounded(file, fkey, check_vec3(file, fkey, value))
        elif fkind == "float":
            out[field] = _bounded(file, fkey, check_float(file, fkey, value))
        elif fkind == "nonneg":
            out[field] = _bounded(file, fkey, check_float(file, fkey, value, low=0.0))
        else:  # lifetime
            out[field] = check_float(file, fkey, value, low=0.0, allow_inf=True)
    if kind in _PLANE_TYPES:
        out["offset"] = out["offset"] / scale
    return out
