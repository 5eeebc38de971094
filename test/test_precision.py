"""`solver.precision`: the float64 build of the kernel package and switching precision at runtime."""

import importlib
import pkgutil

import numpy as np
import pytest
import warp as wp

import csm_ros.solver.kernels as kernel_package
from csm_ros.scenes import load_scene
from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.data.precision import DOUBLE, SINGLE, double_source, precision_of
from csm_ros.spec.params import ParamError, SimParams, apply_overrides
from factories import box_scene

wp.init()


def test_double_source_rules():
    src = '''
import warp as wp
TOL = 1e-6

@wp.func
def f(a: wp.vec3, s: float, keep: wp.vec3f):
    b = wp.mat33(0.0)
    return a * float(2.0) + wp.vec3(s * 0.5), keep

Row = wp.types.vector(length=4, dtype=float)

def host(x: float):
    return float(x) * 0.5
'''
    out = double_source(src)
    kernel, host = out.split("def host")
    assert "a: wp.vec3d" in kernel and "s: wp.float64" in kernel and "keep: wp.vec3f" in kernel
    assert "wp.mat33d(wp.float64(0.0))" in kernel and "wp.float64(wp.float64(2.0))" in kernel
    assert "wp.vec3d(s * wp.float64(0.5))" in kernel
    assert "dtype=wp.float64" in kernel
    assert "TOL = 1e-06" in out  # a module constant stays a Python float in the source
    assert "float(x) * 0.5" in host and "x: float" in host  # host code is not touched


@pytest.mark.parametrize("name", sorted(m.name for m in pkgutil.iter_modules(kernel_package.__path__)))
def test_every_kernel_module_builds_in_float64(name):
    single = importlib.import_module(f"csm_ros.solver.kernels.{name}")
    double = DOUBLE.kernels(name)
    assert double is not single and double.__name__ == f"csm_ros.solver.kernels_f64.{name}"
    kernels = [v for v in vars(double).values() if isinstance(v, wp.Kernel) and v.module.name == double.__name__]
    if kernels:
        wp.load_module(double, device="cpu")  # compiles every kernel of the module in float64
    for kernel in kernels:
        for arg in kernel.adj.args:
            types = [v.type for v in arg.type.vars.values()] if hasattr(arg.type, "vars") else [arg.type]
            for t in types:
                t = getattr(t, "dtype", t)
                assert getattr(t, "_wp_scalar_type_", t) is not wp.float32, f"{kernel.key}.{arg.label} is float32"


def test_precision_parameter():
    assert SimParams().solver_precision == "float32"
    assert apply_overrides(SimParams(), {"solver.precision": "float64"}).solver_precision == "float64"
    with pytest.raises(ParamError):
        apply_overrides(SimParams(), {"solver.precision": "double"})
    assert precision_of("float32") is SINGLE and precision_of("float64").vec3 is wp.vec3d
    with pytest.raises(ValueError):
        precision_of("float16")


def _falling_box(precision):
    scene = box_scene(size=(0.6, 0.2, 0.2), spacing=0.05, n_clusters=6, seed=2)
    return Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu", "solver.precision": precision}))


def test_float64_follows_float32_closely_and_is_double():
    a, b = _falling_box("float32"), _falling_box("float64")
    for _ in range(30):
        a.step()
        b.step()
    assert b.state.particle_q.dtype == wp.vec3d and b.positions().dtype == np.float64
    assert a.positions().dtype == np.float32
    scale = np.abs(b.positions()).max()
    diff = np.abs(a.positions() - b.positions()).max() / scale
    assert 1e-9 < diff < 1e-4  # the same motion; float32 round-off, not another scheme


def test_switching_precision_at_runtime_keeps_the_state():
    sim = _falling_box("float32")
    for _ in range(10):
        sim.step()
    x32, v32, t = sim.positions(), sim.velocities(), sim.time
    sim.update_params(**{"solver.precision": "float64"})
    assert sim.state.particle_q.dtype == wp.vec3d and sim.model.precision is DOUBLE
    np.testing.assert_array_equal(sim.positions(), x32.astype(np.float64))
    np.testing.assert_array_equal(sim.velocities(), v32.astype(np.float64))
    assert sim.time == t and sim.step_count == 10
    sim.step()
    assert np.all(np.isfinite(sim.positions())) and sim.step_count == 11
    sim.update_params(**{"solver.precision": "float32"})
    assert sim.state.particle_q.dtype == wp.vec3f
    sim.step()
    assert sim.positions()[:, 1].mean() < x32[:, 1].mean()  # still falling


def test_fracturing_scene_runs_in_float64():
    """A bundled scene with grips, plasticity and fracture: the same outcome (the heart tears
    into halves), in double."""
    scene = load_scene("broken_heart")
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu", "solver.precision": "float64"}))
    splits = 0
    for _ in range(100):
        splits += len(sim.step().fractures)
    assert splits >= 1 and sim.particle_count > len(scene.bodies[0].positions)
    assert np.all(np.isfinite(sim.positions()))
