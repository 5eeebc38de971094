"""Parameters changed while running: the time step, materials that converge under refinement,
and the non-finite-state policy (`Simulation` module docstring)."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.data.materials import substep_damping, substep_stiffness
from csm_ros.solver.oracles.step import material_per_substep
from csm_ros.spec.params import SimParams, apply_overrides

from factories import box_scene, ground, poison_after_change

G = 9.81


def dropped_box(**params) -> Simulation:
    """A 0.6 m elastic box (~250 particles) 0.3 m above the ground, damped."""
    scene = box_scene(size=(0.6, 0.3, 0.3), spacing=0.06, n_clusters=6, planes=[ground(-0.5)],
                      params={"solver.device": "cpu", "material.stiffness": 1.0, "material.damping": 0.1,
                              "material.max_stretch": 0.1, "solver.constraint_iterations": 8,
                              "solver.relaxation": 0.3, **params})
    return Simulation(scene, scene_params(scene))


def energies(sim) -> tuple[float, float]:
    """(kinetic, potential above the ground) [J]."""
    m = sim.state.topology.particle_mass.numpy()[: sim.particle_count].astype(np.float64)
    x, v = sim.positions().astype(np.float64), sim.velocities().astype(np.float64)
    return float(0.5 * (m * (v * v).sum(1)).sum()), float((m * G * (x[:, 1] + 0.5)).sum())


@pytest.mark.parametrize("pair", [(1 / 60, 1 / 600), (1e-4, 0.05), (1 / 60, 1 / 300)],
                         ids=["60-600Hz", "1e-4-0.05s", "60-300Hz"])
def test_dt_switched_every_step_stays_finite_and_comes_to_rest(pair):
    """The issue's cases (an elastic bar reached inf at step 202 for 1/60 <-> 1/600 s, NaN at
    step 41 for 1e-4 <-> 0.05 s, and kept oscillating for 1/60 <-> 1/300 s): with the materials
    converted per substep and the correction velocities taken over the longer of two
    consecutive substeps, the body falls, lands and settles, never holding more kinetic energy
    than it had potential energy, and without the non-finite policy ever stepping in."""
    sim = dropped_box()
    _, potential0 = energies(sim)
    peak, k = 0.0, 0
    while sim.time < 4.0:
        sim.update_params(**{"solver.dt": pair[k % 2]})
        sim.step()
        k += 1
        kinetic, _ = energies(sim)
        assert math.isfinite(kinetic), f"non-finite at step {k}"
        peak = max(peak, kinetic)
    kinetic, potential = energies(sim)
    assert sim.recoveries == 0
    assert peak < potential0, f"kinetic energy {peak:.3g} J above the {potential0:.3g} J the fall can give"
    assert kinetic < 0.02 * potential0, f"not at rest after 4 s: {kinetic:.3g} J"
    assert potential < 0.6 * potential0  # it fell (from 0.3 m above the ground to resting on it)


def test_runaway_state_from_dt_switched_between_its_bounds_is_recovered():
    """With 4 substeps, solver.dt switched between its bounds (1e-5 s, 0.1 s) every step makes
    the bar unstable while every value stays finite (kinetic energies of 1e78 J): speeds past
    `MAX_SPEED` count as a failed step, so the simulation goes back and refuses the change."""
    from csm_ros.scenes import load_scene
    from csm_ros.solver.kernels.health import MAX_SPEED

    scene = load_scene("bar")
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu", "solver.substeps": 4}))
    fastest = 0.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # (a warning per recovery)
        for k in range(120):
            sim.update_params(**{"solver.dt": 0.1 if k % 2 else 1e-5})
            sim.step()
            v = sim.velocities().astype(np.float64)
            assert np.isfinite(v).all()
            fastest = max(fastest, float(np.sqrt((v * v).sum(1)).max()))
    assert sim.recoveries > 0  # it did run away (the case this is about) ...
    assert fastest <= MAX_SPEED  # ... and no runaway state was kept


def test_substep_material_conversion_keeps_frequency_and_decay():
    """At the rate step the given values; for a substep of r x the rate step a goal pull of the
    same angular frequency (the discrete oscillator cos(theta) = 1 - alpha/2 turns r theta per
    substep) and the same velocity decay per second; the oracle's own formula agrees."""
    for alpha in (0.05, 0.3, 1.0, 2.0):
        assert substep_stiffness(alpha, 1.0) == pytest.approx(alpha, rel=1e-12)
        theta = math.acos(1.0 - alpha / 2.0)
        for r in (0.5, 0.1, 1.0 / 3.0, 1e-3):
            a = substep_stiffness(alpha, r)
            assert math.acos(1.0 - a / 2.0) == pytest.approx(r * theta, rel=1e-9)
            p = apply_overrides(SimParams(), {"material.stiffness": alpha, "material.damping": 0.3,
                                              "material.rate_step": 1 / 60})
            a_oracle, d_oracle = material_per_substep(p, r / 60)
            assert a_oracle == pytest.approx(a, rel=1e-9)
            assert d_oracle == pytest.approx(substep_damping(0.3, r), rel=1e-12)
    assert substep_stiffness(1.0, 5.0) == pytest.approx(2.0)  # capped at a quarter period
    for d in (0.0, 0.1, 0.5, 1.0):
        # the velocity left after one rate step of 1 / r substeps is that of one rate step
        assert (1.0 - substep_damping(d, 0.25)) ** 4 == pytest.approx(1.0 - d, abs=1e-12)


def _stretched_box_motion(substeps: int, seconds: float = 0.5, per_substep: bool = False) -> np.ndarray:
    """Positions [N, 3] after `seconds` of an elastic box released from a 30 % stretch, no
    gravity, no strain limit (a pure shape-matching oscillation), at `substeps` per 1/60 s;
    `per_substep`: the material constants act per substep (the old definition)."""
    scene = box_scene(size=(0.6, 0.3, 0.3), spacing=0.06, n_clusters=6,
                      params={"solver.device": "cpu", "solver.gravity": (0.0, 0.0, 0.0), "material.stiffness": 0.3,
                              "material.damping": 0.05, "material.max_stretch": 10.0,
                              "solver.constraint_iterations": 0, "solver.substeps": substeps,
                              "material.rate_step": 1 / 60 / substeps if per_substep else 1 / 60})
    scene.initial_stretch = (1.3, 1.0, 1.0)
    sim = Simulation(scene, scene_params(scene))
    while sim.time < seconds - 1e-9:
        sim.step()
    return sim.positions().astype(np.float64)


def test_refinement_converges_to_one_motion():
    """Doubling the substeps converges at first order (each halving of h about halves the
    distance to the finest run); with the constants acting per substep (the old definition)
    more substeps made a stiffer material (tending to a rigid body), 5-14x farther from its
    own finest run."""
    def errors(per_substep):
        fine = _stretched_box_motion(32, per_substep=per_substep)
        return [float(np.sqrt(((_stretched_box_motion(s, per_substep=per_substep) - fine) ** 2).sum(1).mean()))
                for s in (1, 2, 4, 8)]

    now, old = errors(False), errors(True)
    orders = [math.log2(a / b) for a, b in zip(now, now[1:])]
    print("RMS distance [m] to 32 substeps at s = 1, 2, 4, 8:", now, "orders:", orders, "per substep:", old)
    assert all(o > 0.7 for o in orders) and np.mean(orders) > 0.9, (now, orders)
    assert all(a < 0.25 * b for a, b in zip(now, old)), (now, old)


def test_nonfinite_state_is_restored_and_the_change_refused():
    """A state that turns non-finite (forced here: no legal parameter change does it any more)
    is detected on the device after the step; the simulation continues from the checkpoint
    taken before the last parameter change, with that change reverted, and says so."""
    sim = dropped_box()
    before = poison_after_change(sim)  # as if a kernel had blown up in the coming step
    with pytest.warns(RuntimeWarning, match="non-finite.*step 6.*checkpoint of step 5.*material.stiffness"):
        report = sim.step()
    assert report.recovery is not None and report.recovery.restored_step == 5
    assert report.recovery.reverted == {"material.stiffness": (0.5, 1.0)}
    assert sim.recoveries == 1 and sim.params.material_stiffness == 1.0
    assert sim.step_count == 5 and np.array_equal(sim.positions(), before)
    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        for _ in range(5):
            assert sim.step().recovery is None
    assert np.isfinite(sim.positions()).all() and sim.step_count == 10


def test_guard_off_leaves_the_state_as_it_is():
    sim = dropped_box()
    sim.guard = False
    sim.step()
    v = sim.state.particle_qd.numpy()
    v[0] = np.nan
    sim.state.particle_qd.assign(v)
    assert sim.step().recovery is None
    assert not np.isfinite(sim.positions()).all() and sim.solver.nonfinite()
