"""Every tunable solver, material, fracture and output parameter, in one place.

`SimParams` is the single source of truth: the ROS node generates its parameter
descriptors (description with units, range, read-only flag) from `PARAM_SPECS`, the
scene loaders validate overrides against it, and the solver reads it.

Names are the dotted ROS parameter names (``material.stiffness``); the dataclass uses
the same names with the dot replaced by an underscore (``material_stiffness``).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

from csm_ros.spec.colliders import colliders_from_text
from csm_ros.spec.errors import SceneError

#: Reference time step of the published scenes [s]: the default `material.rate_step`, the step
#: the per-step material constants (stiffness, damping, flow rate, hardening accumulation,
#: projectile momentum) are defined for; other substeps convert them (`materials.py`).
REFERENCE_DT = 1.0 / 60.0


@dataclass(frozen=True)
class ParamSpec:
    """Metadata of one parameter.

    Attributes:
        name: dotted name, e.g. ``"material.stiffness"``.
        kind: one of ``"float"``, ``"int"``, ``"bool"``, ``"str"``, ``"vec3"``, ``"quat"`` (4 numbers
            x, y, z, w, not all zero; normalised where used).
        default: default value.
        units: SI units (``"1"`` for dimensionless).
        description: one-line meaning.
        low, high: inclusive valid range for numbers (``math.inf`` allowed).
        choices: allowed strings (``None``: any string matching ``pattern``).
        read_only: cannot be changed while running.
        structural: changing it may add/remove a pipeline stage.
    """

    name: str
    kind: str
    default: Any
    units: str
    description: str
    low: float | None = None
    high: float | None = None
    choices: tuple[str, ...] | None = None
    read_only: bool = False
    structural: bool = False

    @property
    def attr(self) -> str:
        return self.name.replace(".", "_")


INF = math.inf
#: The values of ``solver.precision`` (`precision.Precision`).
PRECISIONS = ("float32", "float64")

PARAM_SPECS: tuple[ParamSpec, ...] = (
    ParamSpec("scene", "str", "broken_heart", "-",
              "bundled scene name or path of a scene file (.yaml, reference .json); changing it reloads",
              structural=True),
    ParamSpec("solver.device", "str", "auto", "-",
              "compute device: auto (CUDA when present), cpu, cuda or cuda:N; switching migrates the state"),
    ParamSpec("solver.dt", "float", 1.0 / 60.0, "s", "time step of one published step", 1e-5, 0.1),
    ParamSpec("solver.substeps", "int", 1, "1", "solver substeps per step (each of dt/substeps)", 1, 64),
    ParamSpec("solver.constraint_iterations", "int", 4, "1",
              "strain-limiting (Jacobi) iterations per substep", 0, 100),
    ParamSpec("solver.relaxation", "float", 1.0, "1", "strain-limiting relaxation factor omega", 0.01, 1.0),
    ParamSpec("solver.realtime_factor", "float", 1.0, "1",
              "simulated seconds per wall-clock second; 0 runs as fast as possible", 0.0, 1000.0),
    ParamSpec("solver.gravity", "vec3", (0.0, -9.81, 0.0), "m/s^2", "gravitational acceleration",
              -1000.0, 1000.0),
    ParamSpec("solver.profile", "str", "csm", "-",
              "step variant: csm (this project's step) or reference_2016 (the 2016 reference code's step, "
              "for comparison with its runs; docs/PROFILES.md)", choices=("csm", "reference_2016"), structural=True),
    ParamSpec("solver.precision", "str", "float32", "-",
              "floating-point precision of the state and the kernels: float32, or float64 (slower; follows the "
              "double-precision reference code, docs/PROFILES.md); switching migrates the state",
              choices=PRECISIONS),
    ParamSpec("solver.cpu_threads", "int", 0, "1",
              "host threads of a CPU step (0: the cores of this process's mask that other processes leave "
              "free, followed while running; 1: one thread); results do not depend on it; ignored on CUDA", 0, 1024),
    ParamSpec("solver.checkpoint_interval", "float", 1.0, "s",
              "simulated time between the checkpoints (device copies of the state) that a recovery from a "
              "non-finite or runaway state goes back to; 0: as often as the device lets the host confirm them",
              0.0, 3600.0),
    ParamSpec("solver.seed", "int", 0, "1",
              "added to every body's clustering seed (k-means seeding); 0 keeps the scene's clusters", 0, 2**31 - 1,
              read_only=True),
    ParamSpec("material.stiffness", "float", 1.0, "1",
              "shape-matching stiffness alpha: fraction of the goal offset turned into velocity per "
              "material.rate_step (converted exactly to each substep)", 0.0, 2.0),
    ParamSpec("material.damping", "float", 0.0, "1",
              "fraction of the velocity relative to the cluster velocity removed per material.rate_step",
              0.0, 1.0),
    ParamSpec("material.rate_step", "float", REFERENCE_DT, "s",
              "time step the per-step material constants refer to (stiffness, damping, flow rate, "
              "hardening, projectile momentum); substeps of another length convert them", 1e-5, 1.0),
    ParamSpec("material.max_stretch", "float", 0.1, "1",
              "strain limit gamma: allowed distance from the goal relative to the cluster rest radius",
              0.0, 10.0),
    ParamSpec("material.yield", "float", INF, "1",
              "plastic yield: deviatoric elastic strain above which the material flows; inf disables plasticity",
              0.0, INF, structural=True),
    ParamSpec("material.flow_rate", "float", 0.0, "1",
              "plastic flow rate nu per material.rate_step; 0 disables plasticity", 0.0, 100.0,
              structural=True),
    ParamSpec("material.hardening", "float", 0.0, "1",
              "plastic hardening K: yield increase per unit accumulated strain", -10.0, 100.0),
    ParamSpec("fracture.enabled", "bool", False, "-", "enable fracture", structural=True),
    ParamSpec("fracture.toughness", "float", INF, "1",
              "largest elastic principal stretch minus 1 at which a cluster splits", 0.0, INF),
    ParamSpec("fracture.toughness_boost", "float", 0.0, "1",
              "temporary relative toughness increase after a split", 0.0, 1000.0),
    ParamSpec("fracture.toughness_falloff", "float", INF, "1/s", "decay rate of the toughness boost",
              0.0, INF),
    ParamSpec("fracture.delay_repeated", "bool", True, "-",
              "a split cluster may split again only after its stretch fell below its toughness"),
    ParamSpec("fracture.outlier_threshold", "float", 2.0, "1",
              "members farther than this multiple of their rest offset are split off", 0.0, 1000.0),
    ParamSpec("fracture.min_cluster_size", "int", 4, "1", "clusters with fewer members are culled", 1, 1000),
    ParamSpec("contact.friction", "float", 0.6, "1",
              "fraction of tangential velocity removed on contact (planes, cylinders, pieces of one body); "
              "Coulomb coefficient between bodies",
              0.0, 1.0),
    ParamSpec("contact.restitution", "float", 0.0, "1", "normal restitution coefficient of contacts",
              0.0, 1.0),
    ParamSpec("contact.collisions", "bool", True, "-",
              "particle collisions between separate bodies and fragments (spatial hash; runs only when "
              "there are two or more pieces)", structural=True),
    ParamSpec("contact.particle_radius", "float", 0.0, "m",
              "collision radius of every particle; 0 uses half of each body's median particle spacing",
              0.0, 10.0, read_only=True),
    ParamSpec("projectile.radius", "float", 0.1, "m", "radius of projectiles spawned on the projectile topic",
              1e-4, 100.0),
    ParamSpec("projectile.lifetime", "float", 10.0, "s",
              "projectiles are removed this long after they were fired (inf: when 1e4 m away)", 0.0, INF),
    ParamSpec("projectile.max_count", "int", 64, "1",
              "most projectiles in flight at once; more are refused (a counted rejection)", 0, 100000),
    ParamSpec("projectile.momentum_scale", "float", 0.0, "1",
              "fraction of the projectile velocity added to touched particles", 0.0, 100.0),
    ParamSpec("impulse.radius", "float", 0.1, "m", "radius of particles affected by an impulse command",
              1e-4, 100.0),
    ParamSpec("output.frame_id", "str", "world", "-", "frame_id of published clouds and markers"),
    ParamSpec("output.publish_every", "int", 1, "1",
              "publish the point cloud every N steps (when output.points_rate is 0)", 1, 10000),
    ParamSpec("output.points_rate", "float", 0.0, "Hz",
              "point clouds per second of simulated time (the latest step's cloud once 1/rate s of simulation "
              "time passed since the last one; at most one a step); 0: every output.publish_every steps", 0.0, 1000.0),
    ParamSpec("output.points_fields", "str", "all", "-",
              "fields of each point: xyz (12 bytes), xyz_fragment (+ fragment, 16 bytes), all (+ cluster, strain, "
              "rgb, 28 bytes)", choices=("xyz", "xyz_fragment", "all")),
    ParamSpec("output.points_surface_only", "bool", False, "-",
              "publish only the particles on the outer surface of their fragment (what a depth sensor sees; "
              "recomputed on the device when the topology changes)"),
    ParamSpec("output.points_qos", "str", "default", "-",
              "QoS preset of points: default (output.points_reliability, output.points_depth, output.points_latched) "
              "or sensor_data (best effort, keep last 5, volatile)", choices=("default", "sensor_data"),
              read_only=True),
    ParamSpec("output.publish_clock", "bool", True, "-", "publish simulation time on /clock"),
    ParamSpec("output.parent_frame_id", "str", "", "-",
              "parent frame of output.frame_id on /tf_static (needs tf2_ros); empty publishes no transform"),
    ParamSpec("output.frame_translation", "vec3", (0.0, 0.0, 0.0), "m",
              "origin of output.frame_id in output.parent_frame_id", -1e6, 1e6),
    ParamSpec("output.frame_rotation", "vec3", (0.0, 0.0, 0.0), "rad",
              "roll, pitch, yaw (fixed axes x, y, z) of output.frame_id in output.parent_frame_id", -10.0, 10.0),
    ParamSpec("output.status_interval", "float", 1.0, "s",
              "seconds between the node's one-line INFO status logs (0: none; /diagnostics is unaffected)",
              0.0, 86400.0),
    ParamSpec("output.points_reliability", "str", "reliable", "-", "QoS reliability of points",
              choices=("reliable", "best_effort"), read_only=True),
    ParamSpec("output.points_depth", "int", 2, "1", "QoS keep-last depth of points", 1, 1000, read_only=True),
    ParamSpec("output.points_latched", "bool", False, "-",
              "points transient-local: a late subscriber gets the last output.points_depth clouds", read_only=True),
    ParamSpec("output.markers_latched", "bool", True, "-",
              "fracture_markers transient-local: a late subscriber gets the last output.events_depth arrays",
              read_only=True),
    ParamSpec("output.events_reliability", "str", "reliable", "-",
              "QoS reliability of fracture_events and fracture_markers", choices=("reliable", "best_effort"),
              read_only=True),
    ParamSpec("output.events_depth", "int", 100, "1", "QoS keep-last depth of fracture_events and fracture_markers",
              1, 10000, read_only=True),
    ParamSpec("camera.enabled", "bool", False, "-",
              "publish the virtual depth camera (camera/depth/image, camera/depth/camera_info)"),
    ParamSpec("camera.rate", "float", 10.0, "Hz", "depth images per second of simulated time", 0.01, 1000.0),
    ParamSpec("camera.width", "int", 320, "px", "image width", 1, 4096),
    ParamSpec("camera.height", "int", 240, "px", "image height", 1, 4096),
    ParamSpec("camera.fx", "float", 300.0, "px", "focal length along x", 1e-3, 1e6),
    ParamSpec("camera.fy", "float", 300.0, "px", "focal length along y", 1e-3, 1e6),
    ParamSpec("camera.cx", "float", 159.5, "px", "principal point x (pixel centres at integers)", -1e6, 1e6),
    ParamSpec("camera.cy", "float", 119.5, "px", "principal point y (pixel centres at integers)", -1e6, 1e6),
    ParamSpec("camera.position", "vec3", (0.0, 0.0, 3.0), "m",
              "optical centre in output.frame_id", -1e6, 1e6),
    ParamSpec("camera.orientation", "quat", (1.0, 0.0, 0.0, 0.0), "1",
              "quaternion x, y, z, w of the optical frame (z forward, x right, y down) in output.frame_id; "
              "(1, 0, 0, 0) looks along -z with +y up", -1.0, 1.0),
    ParamSpec("camera.frame_id", "str", "camera_depth_optical_frame", "-",
              "frame_id of the image, camera_info and organized cloud (the optical frame)"),
    ParamSpec("camera.near", "float", 0.05, "m", "nearest depth kept (below camera.far)", 1e-6, 1e6),
    ParamSpec("camera.far", "float", 100.0, "m", "farthest depth kept (above camera.near)", 1e-6, 1e6),
    ParamSpec("camera.organized_cloud", "bool", False, "-",
              "also publish camera/depth/points: an organized PointCloud2 (width x height, x y z, NaN where empty)"),
    ParamSpec("camera.qos", "str", "default", "-",
              "QoS preset of the camera topics: default (reliable, keep last 2, volatile) or sensor_data (best "
              "effort, keep last 5, volatile)", choices=("default", "sensor_data"), read_only=True),
    ParamSpec("commands.queue_depth", "int", 100, "1",
              "keep-last depth of each command subscription (impulse, projectile, plane, interaction)", 1, 100000,
              read_only=True),
    ParamSpec("colliders", "str", "", "-",
              "YAML list of kinematic colliders (fields of a scene's collider interaction, docs/SCENES.md) "
              "added to every scene the node loads", read_only=True),
    ParamSpec("collider_poses.tf_rate", "float", 100.0, "1/s",
              "how often the poses of colliders with pose_source tf are looked up (where tf2_ros is importable)",
              1.0, 1000.0, read_only=True),
    ParamSpec("commands.max_rate", "float", 1000.0, "1/s",
              "most commands per second taken on each command topic (bursts of up to commands.queue_depth); "
              "the rest are rejected and counted", 0.1, 1.0e6),
)

SPEC_BY_NAME: dict[str, ParamSpec] = {s.name: s for s in PARAM_SPECS}

#: Parameters a body may set for itself (`BodySpec.material`; see materials.py).
BODY_PARAMS = ("material.stiffness", "material.damping", "material.max_stretch", "material.yield",
               "material.flow_rate", "material.hardening", "fracture.toughness", "fracture.enabled")


#: Number of components of the vector kinds.
VECTOR_LENGTH = {"vec3": 3, "quat": 4}


def _field(spec: ParamSpec):
    if spec.kind in VECTOR_LENGTH:
        return field(default_factory=lambda d=spec.default: tuple(float(x) for x in d))
    return field(default=spec.default)


SimParams = dataclasses.make_dataclass(
    "SimParams",
    [(s.attr, Any, _field(s)) for s in PARAM_SPECS],
    namespace={
        "__doc__": "All parameters (see PARAM_SPECS for units and ranges). Frozen; use `replace`.",
        "get": lambda self, name: getattr(self, SPEC_BY_NAME[name].attr),
        "replace": lambda self, **kv: apply_overrides(self, kv),
        "to_dict": lambda self: {s.name: getattr(self, s.attr) for s in PARAM_SPECS},
    },
    frozen=True,
)


class ParamError(ValueError):
    """A parameter name or value was refused; the message says which and why."""


def validate_value(name: str, value: Any) -> Any:
    """Return `value` coerced to the parameter's type, or raise `ParamError` with a reason."""
    spec = SPEC_BY_NAME.get(name)
    if spec is None:
        raise ParamError(f"unknown parameter '{name}'")
    kind = spec.kind
    if kind == "bool":
        if not isinstance(value, bool):
            raise ParamError(f"{name}: expected a boolean, got {value!r}")
        return value
    if kind == "str":
        if not isinstance(value, str):
            raise ParamError(f"{name}: expected a string, got {value!r}")
        if spec.choices is not None and value not in spec.choices:
            raise ParamError(f"{name}: '{value}' is not one of {', '.join(spec.choices)}")
        if name == "solver.device":
            _check_device_name(value)
        if name == "colliders":
            try:
                colliders_from_text(value)
            except SceneError as exc:
                raise ParamError(f"colliders: {exc.key}: {exc.reason}") from None
        return value
    if kind in VECTOR_LENGTH:
        length = VECTOR_LENGTH[kind]
        if isinstance(value, (str, bytes, dict)) or not hasattr(value, "__iter__"):
            raise ParamError(f"{name}: expected {length} numbers, got {value!r}")
        try:
            items = list(value)
            if any(isinstance(v, (bool, str, bytes)) for v in items):
                raise TypeError
            vec = tuple(float(v) for v in items)
        except (TypeError, ValueError, OverflowError):
            raise ParamError(f"{name}: expected {length} finite numbers, got {value!r}") from None
        if len(vec) != length:
            raise ParamError(f"{name}: expected {length} numbers, got {len(vec)}")
        for v in vec:
            _check_range(spec, v)
        if kind == "quat" and math.sqrt(sum(v * v for v in vec)) < 1e-6:
            raise ParamError(f"{name}: {vec} is not a rotation (a zero quaternion)")
        return vec
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParamError(f"{name}: expected a number, got {value!r}")
    if kind == "int":
        if isinstance(value, float):
            if not value.is_integer():
                raise ParamError(f"{name}: expected an integer, got {value!r}")
            value = int(value)
        _check_range(spec, value)
        return int(value)
    try:
        value = float(value)
    except OverflowError:
        raise ParamError(f"{name}: {value!r} is beyond the floating-point range") from None
    _check_range(spec, value)
    return value


def _check_range(spec: ParamSpec, v: float) -> None:
    if isinstance(v, int) and abs(v) > 2**53:
        raise ParamError(f"{spec.name}: {v!r} is out of range [{spec.low}, {spec.high}] [{spec.units}]")
    if math.isnan(v):
        raise ParamError(f"{spec.name}: NaN is not allowed")
    if spec.low is not None and v < spec.low:
        raise ParamError(f"{spec.name}: {v} is below the minimum {spec.low} [{spec.units}]")
    if spec.high is not None and v > spec.high:
        raise ParamError(f"{spec.name}: {v} is above the maximum {spec.high} [{spec.units}]")
    if math.isinf(v) and not (spec.high == INF and v > 0):
        raise ParamError(f"{spec.name}: {v} is not finite")


def _check_device_name(value: str) -> None:
    if value in ("auto", "cpu", "cuda"):
        return
    if value.startswith("cuda:") and value[5:].isdigit():
        return
    raise ParamError(f"solver.device: '{value}' is not auto, cpu, cuda or cuda:N")


def apply_overrides(params, overrides: dict[str, Any]):
    """Return a copy of `params` with validated `overrides` (dotted or underscore names)."""
    changes = {}
    for key, value in overrides.items():
        name = key if key in SPEC_BY_NAME else _attr_to_name(key)
        changes[SPEC_BY_NAME[name].attr] = validate_value(name, value)
    return dataclasses.replace(params, **changes)


def _attr_to_name(attr: str) -> str:
    for s in PARAM_SPECS:
        if s.attr == attr:
            return s.name
    raise ParamError(f"unknown parameter '{attr}'")


def check_consistent(params) -> None:
    """Raise `ParamError` when parameters that are valid one by one do not fit together
    (camera.near must be below camera.far)."""
    if not params.camera_near < params.camera_far:
        raise ParamError(f"camera.near ({params.camera_near} m) must be below camera.far ({params.camera_far} m)")


def plasticity_enabled(params) -> bool:
    """Plastic flow runs only with a positive flow rate and a finite yield."""
    return params.material_flow_rate > 0.0 and math.isfinite(params.material_yield)


def fracture_enabled(params) -> bool:
    return bool(params.fracture_enabled) and math.isfinite(params.fracture_toughness)
