"""Parameter descriptors generated from PARAM_SPECS, and validation reasons."""

import math

import pytest
from rcl_interfaces.msg import ParameterType
from rclpy.parameter import Parameter

from csm_ros.ros.parameters import (descriptor_for, descriptors, sim_overrides, to_parameter, to_ros_value,
                                    validate_parameter)
from csm_ros.spec.params import PARAM_SPECS, SPEC_BY_NAME, ParamError, SimParams

DESIGN_NAMES = """scene solver.device solver.dt solver.substeps solver.constraint_iterations solver.realtime_factor
solver.gravity material.stiffness material.damping material.max_stretch material.yield material.flow_rate
material.hardening fracture.enabled fracture.toughness fracture.toughness_boost fracture.toughness_falloff
projectile.radius projectile.momentum_scale impulse.radius output.frame_id output.publish_every
output.publish_clock""".split()


def test_every_design_parameter_has_a_descriptor():
    d = descriptors()
    assert set(DESIGN_NAMES) <= set(d)
    assert list(d) == [s.name for s in PARAM_SPECS]


@pytest.mark.parametrize("spec", PARAM_SPECS, ids=lambda s: s.name)
def test_descriptor(spec):
    d = descriptor_for(spec)
    assert d.name == spec.name and d.description.startswith(spec.description)
    if spec.units not in ("-",):
        assert f"[{spec.units}]" in d.description
    assert d.read_only == spec.read_only
    expected_type = {"float": ParameterType.PARAMETER_DOUBLE, "int": ParameterType.PARAMETER_INTEGER,
                     "bool": ParameterType.PARAMETER_BOOL, "str": ParameterType.PARAMETER_STRING,
                     "vec3": ParameterType.PARAMETER_DOUBLE_ARRAY,
                     "quat": ParameterType.PARAMETER_DOUBLE_ARRAY}[spec.kind]
    assert d.type == expected_type
    finite = spec.low is not None and spec.high is not None and math.isfinite(spec.low) and math.isfinite(spec.high)
    if spec.kind == "float" and finite:
        (r,) = d.floating_point_range
        assert (r.from_value, r.to_value, r.step) == (spec.low, spec.high, 0.0)
    else:
        assert not d.floating_point_range
    if spec.kind == "int" and finite:
        (r,) = d.integer_range
        assert (r.from_value, r.to_value, r.step) == (spec.low, spec.high, 1)
    else:
        assert not d.integer_range
    assert "valid:" in d.additional_constraints


def test_infinite_bound_has_no_ros_range_but_is_documented():
    d = descriptor_for(SPEC_BY_NAME["material.yield"])
    assert not d.floating_point_range and "[0, inf]" in d.additional_constraints
    assert validate_parameter(Parameter("material.yield", value=math.inf)) == math.inf
    with pytest.raises(ParamError, match="below the minimum"):
        validate_parameter(Parameter("material.yield", value=-1.0))


def test_read_only():
    assert descriptor_for(SPEC_BY_NAME["solver.seed"]).read_only


@pytest.mark.parametrize("name,value,reason", [
    ("solver.dt", 0.0, "below the minimum"),
    ("solver.dt", math.nan, "NaN"),
    ("material.stiffness", 3.0, "above the maximum"),
    ("material.stiffness", 1, "expected type DOUBLE"),
    ("solver.substeps", 0, "below the minimum"),
    ("solver.device", "tpu", "not auto, cpu, cuda"),
    ("solver.gravity", [0.0, 1.0], "expected 3 numbers"),
    ("solver.gravity", [0.0, math.inf, 0.0], "above the maximum"),
    ("fracture.enabled", "yes", "expected type BOOL"),
    ("nope", 1.0, "unknown parameter"),
])
def test_refusals_have_reasons(name, value, reason):
    with pytest.raises(ParamError, match=reason):
        validate_parameter(Parameter(name, value=value))


def test_round_trip_defaults():
    defaults = SimParams()
    params = [to_parameter(s.name, defaults.get(s.name)) for s in PARAM_SPECS]
    assert sim_overrides(params) == {s.name: defaults.get(s.name) for s in PARAM_SPECS}
    assert to_ros_value("solver.gravity", (0, -1, 0)) == [0.0, -1.0, 0.0]
    assert validate_parameter(Parameter("solver.gravity", value=[0.0, -1.0, 0.0])) == (0.0, -1.0, 0.0)


def test_non_solver_parameters_are_skipped():
    assert sim_overrides([Parameter("use_sim_time", value=True)]) == {}


def test_markdown_table_lists_every_parameter():
    from csm_ros.ros.parameters import markdown_table
    table = markdown_table()
    for s in PARAM_SPECS:
        assert f"| `{s.name}` |" in table
    assert all(line.count("|") - line.count("\\|") == 7 for line in table.splitlines())


def test_readme_and_node_docs_hold_the_current_parameter_tables():
    """The README's brief table and docs/NODE.md's full one are the generated ones (regenerate
    with ``python -m csm_ros.ros.parameters [--brief]``)."""
    from pathlib import Path

    from csm_ros.ros.parameters import markdown_table
    root = Path(__file__).resolve().parents[2]
    brief = markdown_table(brief=True)
    assert all(line.count("|") - line.count("\\|") == 5 for line in brief.splitlines())
    assert brief in (root / "README.md").read_text(encoding="utf-8")
    assert markdown_table() in (root / "docs" / "NODE.md").read_text(encoding="utf-8")
