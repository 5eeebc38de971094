"""Property-based fuzzing of command messages and parameter values (hypothesis).

* nav_msgs/Odometry with arbitrary floats (NaN, Inf, huge, subnormal), odd frame ids, empty and
  unicode plane names, zero quaternions and negative radii go through `impulse_from_odometry`,
  `projectile_from_odometry` and `plane_from_odometry`, and what they accept goes on into the
  `Control` methods. Property: a command is either accepted, with every number finite (and a
  positive radius, a unit normal), or refused with a `CommandError` that gives a reason.
* Every `PARAM_SPECS` entry gets random values of random types through `validate_value`.
  Property: an accepted value has the parameter's type and lies in its range; a refused one
  raises `ParamError` naming the parameter.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import event, given, settings
from hypothesis import strategies as st
from nav_msgs.msg import Odometry

from csm_ros.ros.commands import (CommandError, ImpulseCommand, PlaneCommand, PlaneRemovalCommand,
                                  ProjectileCommand, impulse_from_odometry, plane_from_odometry,
                                  projectile_from_odometry)
from csm_ros.solver.commands.control import Control
from csm_ros.spec.params import PARAM_SPECS, SPEC_BY_NAME, VECTOR_LENGTH, ParamError, validate_value

FRAME = "world"
FUZZ = settings(max_examples=300, deadline=None)

#: Floats that break arithmetic: NaN, +-Inf, huge (squares overflow), subnormal, signed zeros.
NASTY = st.one_of(
    st.sampled_from([0.0, -0.0, 1.0, -1.0, math.nan, math.inf, -math.inf, 1e308, -1e308, 1e200, 1e-320,
                     5e-324, 1e154, 1e-170]),
    st.floats(allow_nan=True, allow_infinity=True),
    st.floats(min_value=-10.0, max_value=10.0),
)
#: ROS strings must be encodable as UTF-8 (no lone surrogates).
TEXT = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)
FRAMES = st.one_of(st.sampled_from(["", FRAME, "/" + FRAME, "map", "World", " world", "world/", "wörld", "/", "//world"]),
                   TEXT)


@st.composite
def odometry(draw):
    m = Odometry()
    m.header.frame_id = draw(FRAMES)
    m.child_frame_id = draw(st.one_of(st.sampled_from(["", " ", "floor", "grip", "\u5e73\u9762", "a" * 200]), TEXT))
    p, t = m.pose.pose, m.twist.twist
    p.position.x, p.position.y, p.position.z = (draw(NASTY) for _ in range(3))
    quat = draw(st.one_of(st.just((0.0, 0.0, 0.0, 0.0)), st.just((0.0, 0.0, 0.0, 1.0)),
                          st.tuples(NASTY, NASTY, NASTY, NASTY)))
    p.orientation.x, p.orientation.y, p.orientation.z, p.orientation.w = quat
    t.linear.x, t.linear.y, t.linear.z = (draw(NASTY) for _ in range(3))
    t.angular.x, t.angular.y, t.angular.z = (draw(NASTY) for _ in range(3))
    cov = list(m.pose.covariance)
    cov[0] = draw(st.one_of(st.just(0.0), NASTY))
    m.pose.covariance = cov
    return m


def _finite(*values) -> bool:
    return all(math.isfinite(float(v)) for vec in values for v in (vec if isinstance(vec, tuple) else (vec,)))


def _projectiles(control) -> list:
    """The live projectiles of a Control (a list, or the Projectile entries of its interactions)."""
    if hasattr(control, "projectiles"):
        return list(control.projectiles)
    return [v for v in control.interactions.values() if type(v).__name__ == "Projectile"]


def _plane(control, name):
    planes = control.planes if hasattr(control, "planes") else control.interactions
    return planes[name]


def _check_projectile(pr) -> None:
    for attr in ("start", "velocity"):
        assert np.all(np.isfinite(np.asarray(getattr(pr, attr), dtype=np.float64))), (attr, pr)
    assert math.isfinite(pr.radius) and pr.radius > 0 and math.isfinite(pr.momentum_scale) and pr.momentum_scale >= 0


def _refused(exc: CommandError) -> None:
    assert isinstance(exc, CommandError) and str(exc).strip(), repr(exc)


def _reference_z_axis(q) -> np.ndarray:
    """The z axis of a quaternion computed without overflow (scaled by its largest component)."""
    v = np.array([q.x, q.y, q.z, q.w], dtype=np.float64)
    v = v / np.abs(v).max()
    x, y, z, w = v / np.linalg.norm(v)
    axis = np.array([2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y)])
    return axis / np.linalg.norm(axis)


@FUZZ
@given(msg=odometry(), radius=st.floats(1e-4, 100.0))
def test_impulse_fuzz(msg, radius):
    try:
        c = impulse_from_odometry(msg, frame_id=FRAME, radius=radius)
    except CommandError as exc:
        event("refused")
        _refused(exc)
        return
    event("accepted")
    assert isinstance(c, ImpulseCommand)
    assert _finite(c.center, c.linear, c.angular, c.radius) and c.radius > 0.0
    Control().add_impulse(c.center, c.radius, c.linear, c.angular)  # what the node does next


@FUZZ
@given(msg=odometry(), radius=st.floats(1e-4, 100.0), momentum_scale=st.one_of(st.floats(0.0, 100.0), NASTY))
def test_projectile_fuzz(msg, radius, momentum_scale):
    try:
        c = projectile_from_odometry(msg, frame_id=FRAME, radius=radius, momentum_scale=momentum_scale)
    except CommandError as exc:
        event("refused")
        _refused(exc)
        return
    event("accepted")
    assert isinstance(c, ProjectileCommand)
    assert _finite(c.start, c.velocity, c.radius, c.momentum_scale) and c.radius > 0 and c.momentum_scale >= 0
    control = Control()
    control.add_projectile(c.start, c.velocity, c.radius, c.momentum_scale, time=0.0)
    (pr,) = _projectiles(control)
    _check_projectile(pr)


@FUZZ
@given(msg=odometry(), known=st.booleans())
def test_plane_fuzz(msg, known):
    control = Control()
    if known and msg.child_frame_id.strip():
        control.set_plane(msg.child_frame_id.strip(), (0.0, 0.0, 0.0), (0.0, 1.0, 0.0))
    try:
        c = plane_from_odometry(msg, frame_id=FRAME)
    except CommandError as exc:
        event("refused")
        _refused(exc)
        return
    if isinstance(c, PlaneRemovalCommand):
        event("removal")
        assert c.name and c.name == c.name.strip()
        try:
            control.remove_plane(c.name)
            assert known and not control.has_plane(c.name)
        except CommandError as exc:  # removing an unknown plane is refused (at apply time)
            assert not known
            _refused(exc)
        return
    event("plane")
    assert isinstance(c, PlaneCommand) and c.name
    assert _finite(c.point, c.normal, c.velocity)
    assert abs(math.sqrt(sum(x * x for x in c.normal)) - 1.0) < 1e-9
    control.set_plane(c.name, c.point, c.normal, c.velocity)
    assert control.has_plane(c.name)


def _plane_normal(q):
    msg = Odometry()
    msg.child_frame_id = "p"
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    return plane_from_odometry(msg, frame_id=FRAME).normal, _reference_z_axis(o)


def test_plane_normal_of_huge_quaternion():
    normal, expected = _plane_normal((0.0, 1e308, 0.0, 0.0))
    np.testing.assert_allclose(normal, expected, atol=1e-9)


#: Quaternion components up to this magnitude in the property test (huge ones: test_plane_normal_of_huge_quaternion).
QUAT_MAX = 1e150


@settings(max_examples=300, deadline=None)
@given(q=st.tuples(NASTY, NASTY, NASTY, NASTY).filter(
    lambda q: all(math.isfinite(c) and abs(c) <= QUAT_MAX for c in q) and max(abs(c) for c in q) > 0.0))
def test_plane_normal_matches_quaternion(q):
    """The accepted normal is the z axis of the (normalised) orientation."""
    msg = Odometry()
    msg.child_frame_id = "p"
    o = msg.pose.pose.orientation
    o.x, o.y, o.z, o.w = q
    try:
        c = plane_from_odometry(msg, frame_id=FRAME)
    except CommandError as exc:  # too close to zero to define an axis
        _refused(exc)
        event("refused")
        return
    event("accepted")
    np.testing.assert_allclose(c.normal, _reference_z_axis(o), atol=1e-9)


# -------------------------------------------------------------------------------------------------
# Control methods with arbitrary Python values (what a script or another node might pass)

#: Values of the wrong shape or type. Integers beyond the float range and None as a scalar are
#: left to the explicit tests below.
VECS = st.one_of(
    st.tuples(NASTY, NASTY, NASTY), st.lists(NASTY, max_size=5), st.sampled_from(["abc", "", "1 2 3", {}, {"a": 1}]),
    st.just([[1.0, 2.0, 3.0]]), st.just(np.zeros(3)), st.just(np.ones((3, 1))),
)
SCALARS = st.one_of(NASTY, st.integers(-(10**6), 10**6), st.sampled_from(["1", "x", "", [], [1.0], "nan"]))


@FUZZ
@given(center=VECS, radius=SCALARS, linear=VECS, angular=VECS)
def test_control_impulse_fuzz(center, radius, linear, angular):
    control = Control()
    try:
        control.add_impulse(center, radius, linear, angular)
    except CommandError as exc:
        _refused(exc)
        return
    (imp,) = control.take_impulses()
    assert np.all(np.isfinite(imp.center)) and np.all(np.isfinite(imp.linear)) and np.all(np.isfinite(imp.angular))
    assert math.isfinite(imp.radius) and imp.radius > 0


@FUZZ
@given(start=VECS, velocity=VECS, radius=SCALARS, momentum_scale=st.one_of(NASTY, st.integers(-5, 5)),
       time=st.floats(0.0, 1e6))
def test_control_projectile_fuzz(start, velocity, radius, momentum_scale, time):
    control = Control()
    try:
        control.add_projectile(start, velocity, radius, momentum_scale, time=time)
    except CommandError as exc:
        _refused(exc)
        return
    (pr,) = _projectiles(control)
    _check_projectile(pr)


@FUZZ
@given(name=st.one_of(TEXT, st.sampled_from([None, 3, b"x", ["p"]])), point=VECS, normal=VECS, velocity=VECS)
def test_control_plane_fuzz(name, point, normal, velocity):
    try:
        if np.abs(np.asarray(normal, dtype=np.float64)).max() > QUAT_MAX:
            return  # known: see test_control_plane_huge_normal
    except (TypeError, ValueError):
        pass
    control = Control()
    try:
        control.set_plane(name, point, normal, velocity)
    except CommandError as exc:
        _refused(exc)
        return
    pl = _plane(control, name)
    assert np.all(np.isfinite(pl.point)) and np.all(np.isfinite(pl.velocity))
    assert abs(np.linalg.norm(pl.normal) - 1.0) < 1e-9


HUGE_INT = 10**400


def test_control_plane_huge_normal():
    control = Control()
    try:
        control.set_plane("p", (0.0, 0.0, 0.0), (0.0, 0.0, 1e308))
    except CommandError:
        return  # refusing is fine too
    np.testing.assert_allclose(_plane(control, "p").normal, (0.0, 0.0, 1.0))


@pytest.mark.parametrize("call", [
    lambda c: c.add_impulse((0, 0, 0), HUGE_INT, (0, 0, 0)),
    lambda c: c.add_impulse((HUGE_INT, 0, 0), 0.1, (0, 0, 0)),
    lambda c: c.add_projectile((0, 0, 0), (0, 0, 0), 0.1, None),
    lambda c: c.add_projectile((0, 0, 0), (0, 0, 0), 0.1, HUGE_INT),
], ids=["impulse_radius_huge_int", "impulse_center_huge_int", "projectile_scale_none", "projectile_scale_huge_int"])
def test_control_refuses_unconvertible_numbers(call):
    with pytest.raises(CommandError):
        call(Control())


# -------------------------------------------------------------------------------------------------
# parameter values

VALUES = st.one_of(
    st.booleans(), st.none(), st.integers(-(2**70), 2**70), NASTY, TEXT,
    st.sampled_from(["auto", "cpu", "cuda", "cuda:0", "cuda:x", "gpu", "world", "", "1.0", "inf", "nan"]),
    st.lists(NASTY, max_size=4), st.tuples(NASTY, NASTY, NASTY), st.lists(st.integers(-2000, 2000), min_size=3, max_size=3),
    st.sampled_from([[True, False, True], [None, 0, 0], ["1", "2", "3"], {}, {"x": 1}, (1.0, 2.0)]),
)


def _in_range(spec, v) -> bool:
    return (spec.low is None or v >= spec.low) and (spec.high is None or v <= spec.high) and not math.isnan(v)


@settings(max_examples=600, deadline=None)
@given(spec=st.sampled_from(PARAM_SPECS), value=VALUES)
def test_param_values_fuzz(spec, value):
    if spec.kind in VECTOR_LENGTH and isinstance(value, str):
        return  # known: a string is read as its characters (see test_param_string_as_vec3)
    try:
        out = validate_value(spec.name, value)
    except ParamError as exc:
        event(f"{spec.kind}: refused")
        assert spec.name in str(exc) and str(exc).split(":", 1)[-1].strip(), str(exc)
        return
    event(f"{spec.kind}: accepted")
    if spec.kind == "bool":
        assert out is value
    elif spec.kind == "str":
        assert isinstance(out, str) and out == value
        assert spec.choices is None or out in spec.choices
    elif spec.kind == "int":
        assert type(out) is int and _in_range(spec, out) and not isinstance(value, bool)
    elif spec.kind == "float":
        assert type(out) is float and _in_range(spec, out) and not isinstance(value, bool)
        assert math.isfinite(out) or (out == math.inf and spec.high == math.inf)
    else:
        assert type(out) is tuple and len(out) == VECTOR_LENGTH[spec.kind]
        assert all(type(x) is float and _in_range(spec, x) and math.isfinite(x) for x in out)
        assert spec.kind != "quat" or any(out)


@pytest.mark.parametrize("name", [s.name for s in PARAM_SPECS if s.kind in ("float", "int", "vec3", "quat")])
@pytest.mark.parametrize("end", ["low", "high"])
def test_param_range_ends_accepted_and_beyond_refused(name, end):
    spec = SPEC_BY_NAME[name]
    bound = getattr(spec, end)
    if bound is None or not math.isfinite(bound):
        pytest.skip("no finite bound")
    wrap = (lambda v: (v,) * VECTOR_LENGTH[spec.kind]) if spec.kind in VECTOR_LENGTH else (lambda v: v)
    validate_value(name, wrap(int(bound) if spec.kind == "int" else float(bound)))
    beyond = bound - 1 if end == "low" else bound + 1
    if spec.kind == "float":
        beyond = math.nextafter(bound, -math.inf if end == "low" else math.inf)
    with pytest.raises(ParamError, match=name.replace(".", r"\.")):
        validate_value(name, wrap(int(beyond) if spec.kind == "int" else float(beyond)))


@pytest.mark.parametrize("name, value", [("solver.dt", HUGE_INT), ("solver.gravity", [HUGE_INT, 0, 0]),
                                         ("solver.substeps", HUGE_INT)])
def test_param_huge_integer_refused(name, value):
    with pytest.raises(ParamError):
        validate_value(name, value)


def test_param_string_as_vec3():
    with pytest.raises(ParamError):
        validate_value("solver.gravity", "123")
