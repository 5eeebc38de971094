"""ROS parameter descriptors and validation generated from `csm_ros.spec.params.PARAM_SPECS`.

`PARAM_SPECS` is the single source: each spec becomes one declared parameter whose descriptor
carries the description with units, the range (where ROS can express it) and the read-only
flag. ROS ranges cannot hold infinity, so a parameter with an infinite bound gets no range in
its descriptor; `validate_parameter` (used by the node's on-set callback) applies the full
check of `validate_value` in every case and returns its reason.
"""

from __future__ import annotations

import re

import math
from typing import Any, Iterable

from rcl_interfaces.msg import (FloatingPointRange, IntegerRange, ParameterDescriptor,
                                ParameterType)
from rclpy.parameter import Parameter

from csm_ros.spec.params import PARAM_SPECS, SPEC_BY_NAME, VECTOR_LENGTH, ParamError, ParamSpec, validate_value

_ROS_TYPE = {
    "float": ParameterType.PARAMETER_DOUBLE,
    "int": ParameterType.PARAMETER_INTEGER,
    "bool": ParameterType.PARAMETER_BOOL,
    "str": ParameterType.PARAMETER_STRING,
    "vec3": ParameterType.PARAMETER_DOUBLE_ARRAY,
    "quat": ParameterType.PARAMETER_DOUBLE_ARRAY,
}

_PARAM_TYPE = {
    ParameterType.PARAMETER_DOUBLE: Parameter.Type.DOUBLE,
    ParameterType.PARAMETER_INTEGER: Parameter.Type.INTEGER,
    ParameterType.PARAMETER_BOOL: Parameter.Type.BOOL,
    ParameterType.PARAMETER_STRING: Parameter.Type.STRING,
    ParameterType.PARAMETER_DOUBLE_ARRAY: Parameter.Type.DOUBLE_ARRAY,
}


def ros_type(spec: ParamSpec) -> int:
    """`rcl_interfaces.msg.ParameterType` constant of a spec."""
    return _ROS_TYPE[spec.kind]


def _fmt(v: float) -> str:
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return f"{v:g}"


def range_text(spec: ParamSpec) -> str:
    """Human-readable valid values, e.g. ``[0, inf]`` or ``auto | cpu | cuda | cuda:N``."""
    if spec.name == "solver.device":
        return "auto | cpu | cuda | cuda:N"
    if spec.choices:
        return " | ".join(spec.choices)
    if spec.low is None and spec.high is None:
        return "any" if spec.kind != "bool" else "true | false"
    fmt = (lambda v: str(int(v)) if math.isfinite(v) else _fmt(v)) if spec.kind == "int" else _fmt
    lo = fmt(spec.low) if spec.low is not None else "-inf"
    hi = fmt(spec.high) if spec.high is not None else "inf"
    each = "each component in " if spec.kind in VECTOR_LENGTH else ""
    return f"{each}[{lo}, {hi}]"


def descriptor_for(spec: ParamSpec) -> ParameterDescriptor:
    """The ParameterDescriptor of one spec."""
    units = "" if spec.units == "-" else f" [{spec.units}]"
    d = ParameterDescriptor()
    d.name = spec.name
    d.type = ros_type(spec)
    d.description = f"{spec.description}{units}"
    constraints = [f"valid: {range_text(spec)}"]
    if spec.kind == "vec3":
        constraints.append("3 values (x, y, z)")
    elif spec.kind == "quat":
        constraints.append("4 values (x, y, z, w), not all zero; normalised where used")
    if spec.read_only:
        constraints.append("read-only: set at startup (command line or params file)")
    if spec.structural:
        constraints.append("changing it may rebuild the solver pipeline")
    d.additional_constraints = "; ".join(constraints)
    d.read_only = bool(spec.read_only)
    lo, hi = spec.low, spec.high
    finite = lo is not None and hi is not None and math.isfinite(lo) and math.isfinite(hi)
    if finite and spec.kind == "float":
        d.floating_point_range = [FloatingPointRange(from_value=float(lo), to_value=float(hi), step=0.0)]
    elif finite and spec.kind == "int":
        d.integer_range = [IntegerRange(from_value=int(lo), to_value=int(hi), step=1)]
    return d


def descriptors() -> dict[str, ParameterDescriptor]:
    """Descriptor of every parameter, keyed by dotted name, in `PARAM_SPECS` order."""
    return {s.name: descriptor_for(s) for s in PARAM_SPECS}


def to_ros_value(name: str, value: Any) -> Any:
    """A SimParams value as a ROS parameter value (vec3, quat -> list of floats)."""
    spec = SPEC_BY_NAME[name]
    if spec.kind in VECTOR_LENGTH:
        return [float(v) for v in value]
    if spec.kind == "float":
        return float(value)
    if spec.kind == "int":
        return int(value)
    return value


def to_parameter(name: str, value: Any) -> Parameter:
    """A typed rclpy Parameter for a SimParams value."""
    spec = SPEC_BY_NAME[name]
    return Parameter(name, _PARAM_TYPE[ros_type(spec)], to_ros_value(name, value))


def double_from_text(param: Parameter) -> Parameter:
    """A STRING value of a double parameter that spells a float (``inf``, ``-inf``, ``1e-05``,
    YAML's ``.inf``) as a DOUBLE parameter; any other parameter unchanged.

    `ros2 param load` (rclpy's `parameter_dict_from_yaml_file`) reads the file with YAML, turns
    each value back into text with ``str`` and guesses its type from that text with YAML again:
    a dumped ``.inf`` becomes ``'inf'`` and ``1.0e-05`` becomes ``'1e-05'``, both strings to
    YAML 1.1, so rclpy's type check would refuse them before the node sees them.
    """
    spec = SPEC_BY_NAME.get(param.name)
    if spec is None or spec.kind != "float" or param.type_ != Parameter.Type.STRING:
        return param
    text = param.value.strip().lower()
    if text.lstrip("+-") in (".inf", ".nan"):
        text = text.replace(".", "", 1)
    try:
        value = float(text)
    except ValueError:
        return param
    return Parameter(param.name, Parameter.Type.DOUBLE, value)


def validate_parameter(param: Parameter) -> Any:
    """The SimParams value of a ROS parameter, or `ParamError` with the reason.

    Checks the ROS type first (a DOUBLE parameter set to an integer is refused, as rclpy would,
    but with a hint), then `validate_value` (ranges including infinite bounds, NaN, choices).
    """
    spec = SPEC_BY_NAME.get(param.name)
    if spec is None:
        raise ParamError(f"unknown parameter '{param.name}'")
    expected = _PARAM_TYPE[ros_type(spec)]
    if param.type_ != expected:
        hint = " (write floating-point values with a decimal point, e.g. 1.0)" \
            if expected in (Parameter.Type.DOUBLE, Parameter.Type.DOUBLE_ARRAY) else ""
        raise ParamError(f"{param.name}: expected type {expected.name}, got {param.type_.name}{hint}")
    value = param.value
    if spec.kind in VECTOR_LENGTH:
        value = tuple(value)
    return validate_value(param.name, value)


def sim_overrides(params: Iterable[Parameter]) -> dict[str, Any]:
    """Validated ``{dotted name: value}`` of the solver parameters among `params`.

    Parameters that are not solver parameters (``use_sim_time`` ...) are skipped; the first
    invalid one raises `ParamError`.
    """
    out = {}
    for p in params:
        if p.name in SPEC_BY_NAME:
            out[p.name] = validate_parameter(p)
    return out


#: Parameter groups the README's brief table leaves to docs/NODE.md (the node's interface settings).
BRIEF_LEFT_OUT = ("output.", "commands.", "camera.")


def markdown_table(brief: bool = False) -> str:
    """The parameter table of docs/NODE.md (name, type, units, default, valid values, meaning);
    `brief`: the README's (the simulation parameters that can change while running, not the
    output.* / commands.* interface settings: name, default, valid values with units, the
    meaning's first clause)."""
    ros_names = {"float": "double", "int": "integer", "bool": "bool", "str": "string", "vec3": "double[3]",
                 "quat": "double[4]"}
    if brief:
        rows = ["| parameter | default | valid [units] | meaning |", "|---|---|---|---|"]
    else:
        rows = ["| parameter | type | units | default | valid | meaning |", "|---|---|---|---|---|---|"]
    for s in PARAM_SPECS:
        if brief and (s.read_only or s.name.startswith(BRIEF_LEFT_OUT)):
            continue
        default = s.default
        if s.kind == "float":
            default = _fmt(default)
        elif s.kind in VECTOR_LENGTH:
            default = "[" + ", ".join(_fmt(v) for v in default) + "]"
        elif s.kind == "bool":
            default = str(default).lower()
        flags = " (read-only)" if s.read_only else ""
        valid = range_text(s).replace("|", "\\|")
        if brief:
            units = "" if s.units in ("-", "1") else f" {s.units}"
            meaning = re.split(r"; |: ", s.description)[0]
            if meaning.count("(") > meaning.count(")"):  # the clause ended inside a parenthesis
                meaning = meaning[:meaning.rindex(" (")]
            rows.append(f"| `{s.name}` | {default} | {valid}{units} | {meaning}{flags} |")
        else:
            rows.append(f"| `{s.name}` | {ros_names[s.kind]} | {s.units} | {default} | {valid} | "
                        f"{s.description}{flags} |")
    return "\n".join(rows)


if __name__ == "__main__":
    import sys

    print(markdown_table(brief="--brief" in sys.argv[1:]))
