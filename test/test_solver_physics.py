"""Physical properties of the Warp step (CPU in CI; every case on every available device)."""

import math

import numpy as np
import pytest
import warp as wp

from csm_ros.solver import Simulation, scene_params
from csm_ros.bench.accuracy import rigid_fit_error
from factories import box_scene, ground

wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


def make(device, scene=None, **overrides):
    scene = scene or box_scene(n_clusters=8)
    return Simulation(scene, scene_params(scene, overrides={"solver.device": device, **overrides}))


def set_state(sim, x=None, v=None):
    cap = sim.model.particle_capacity
    for arr, val in ((sim.state.particle_q, x), (sim.state.particle_qd, v)):
        if val is not None:
            full = np.zeros((cap, 3), np.float32)
            full[: len(val)] = val
            arr.assign(full)



@pytest.mark.parametrize("device", DEVICES)
def test_linear_momentum_conserved_in_free_flight(device):
    """No planes, no damping, no gravity: a deformed, spinning, translating body keeps its
    linear momentum while shape matching and strain limiting act (1e-6 relative)."""
    sim = make(device, **{"solver.gravity": (0, 0, 0), "material.damping": 0.0, "material.stiffness": 0.5,
                          "material.max_stretch": 0.02})
    rng = np.random.default_rng(3)
    x0 = sim.positions().astype(np.float64)
    x = x0 @ (np.eye(3) + 0.05 * rng.standard_normal((3, 3))).T
    v = np.array([1.0, -2.0, 0.5]) + np.cross([0.5, 1.0, 0.2], x)
    set_state(sim, x, v)
    # the masses the solver integrates (float32 sums of the effective membership masses)
    m = sim.state.topology.particle_mass.numpy()[: sim.particle_count].astype(np.float64)
    p0 = m @ sim.velocities().astype(np.float64)
    for _ in range(120):
        sim.step()
    p1 = m @ sim.velocities().astype(np.float64)
    assert np.linalg.norm(p1 - p0) / np.linalg.norm(p0) < 1e-6
    # the body really deformed and recovered (forces were acting)
    assert np.abs(sim.velocities() - v).max() > 0.1


@pytest.mark.parametrize("device", DEVICES)
def test_spinning_body_at_stiffness_one_stays_rigid(device):
    """A sudden spin excites an undamped breathing oscillation of amplitude O((omega h)^2) (the
    rotation increment h omega x r is not rigid); at omega h ~ 2e-3 it stays below 1e-4."""
    sim = make(device, **{"solver.gravity": (0, 0, 0), "material.stiffness": 1.0, "solver.substeps": 2})
    rest = sim.state.topology.host().rest_positions
    omega = np.array([0.1, 0.25, 0.05])
    x = sim.positions().astype(np.float64)
    set_state(sim, v=np.cross(omega, x - x.mean(0)))
    masses = sim.state.topology.host().masses
    worst = 0.0
    for i in range(1000):
        sim.step()
        if i % 50 == 49:
            worst = max(worst, rigid_fit_error(sim.positions().astype(np.float64), rest, masses))
    assert worst < 1e-4, f"shape error {worst:.2e} of the body size"
    # and it is still spinning (shape matching keeps the angular velocity, it does not stop it)
    v = sim.velocities()
    assert np.linalg.norm(v, axis=1).max() > 0.05


@pytest.mark.parametrize("device", DEVICES)
def test_elastic_recovery_after_deformation(device):
    sim = make(device, **{"solver.gravity": (0, 0, 0), "material.stiffness": 0.5, "material.damping": 0.2})
    rest = sim.state.topology.host().rest_positions
    x = sim.positions().astype(np.float64)
    set_state(sim, x=x * np.array([1.25, 0.85, 1.0]))
    masses = sim.state.topology.host().masses
    e0 = rigid_fit_error(sim.positions().astype(np.float64), rest, masses)
    for _ in range(300):
        sim.step()
    e1 = rigid_fit_error(sim.positions().astype(np.float64), rest, masses)
    assert e0 > 0.02
    assert e1 < 1e-3 * 0.05 / 0.05 and e1 < e0 / 50, f"residual shape error {e1:.2e} (start {e0:.2e})"


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("substeps", [1, 4])
def test_free_fall_matches_analytic_trajectory(device, substeps):
    g = np.array([0.0, -9.81, 0.0])
    v0 = np.array([0.5, 2.0, 0.0])
    scene = box_scene(n_clusters=4, velocity=tuple(v0))
    sim = make(device, scene, **{"solver.gravity": tuple(g), "solver.substeps": substeps, "solver.dt": 0.01})
    c0 = sim.positions().astype(np.float64).mean(0)
    n = 100
    for _ in range(n):
        sim.step()
    t = n * 0.01
    h = 0.01 / substeps
    k = n * substeps
    # symplectic Euler: x_k = x0 + k h v0 + h^2 g k(k+1)/2  ->  0.5 g t^2 as h -> 0
    expected = c0 + t * v0 + g * h * h * k * (k + 1) / 2
    c1 = sim.positions().astype(np.float64).mean(0)
    assert np.abs(c1 - expected).max() < 1e-4
    assert np.abs(c1 - (c0 + t * v0 + 0.5 * g * t * t)).max() < 0.06 / substeps


@pytest.mark.parametrize("device", DEVICES)
def test_plasticity_deforms_permanently_only_above_yield(device):
    def stretched_then_released(yield_strain):
        sim = make(device, **{"solver.gravity": (0, 0, 0), "material.stiffness": 0.5, "material.damping": 0.3,
                              "material.yield": yield_strain, "material.flow_rate": 0.5,
                              "material.max_stretch": 10.0})
        rest = sim.state.topology.host().rest_positions
        x = sim.positions().astype(np.float64)
        set_state(sim, x=x * np.array([1.3, 1 / np.sqrt(1.3), 1 / np.sqrt(1.3)]))
        for _ in range(400):
            sim.step()
        return rigid_fit_error(sim.positions().astype(np.float64), rest, sim.state.topology.host().masses)

    below = stretched_then_released(0.8)  # the applied deviatoric strain (~0.4) is below this yield
    above = stretched_then_released(0.02)
    assert below < 1e-3, f"elastic below yield, residual {below:.2e}"
    assert above > 0.01, f"permanent set above yield, residual {above:.2e}"


@pytest.mark.parametrize("device", DEVICES)
def test_resting_on_ground_has_no_penetration(device):
    scene = box_scene(n_clusters=6, planes=[ground(-0.5)])
    sim = make(device, scene, **{"material.damping": 0.5})
    for _ in range(480):
        sim.step()
    y = sim.positions()[:, 1]
    assert y.min() >= -0.5 - 1e-5
    assert np.abs(sim.velocities()).max() < 0.05


@pytest.mark.parametrize("device", DEVICES)
def test_projectile_pushes_particles_with_the_right_sign(device):
    sim = make(device, **{"solver.gravity": (0, 0, 0)})
    m = sim.state.topology.particle_mass.numpy()[: sim.particle_count].astype(np.float64)
    p0 = m @ sim.velocities().astype(np.float64)
    sim.control.add_projectile(start=(-1.0, 0.0, 0.0), velocity=(3.0, 0.0, 0.0), radius=0.1, momentum_scale=0.0,
                               time=sim.time)
    for _ in range(40):
        sim.step()
    p1 = m @ sim.velocities().astype(np.float64)
    assert p1[0] - p0[0] > 0.05 * m.sum(), "the body is pushed along +x"
    assert np.isfinite(sim.positions()).all()


@pytest.mark.parametrize("substeps", [1, 4])
def test_fast_spin_keeps_its_angular_momentum(substeps):
    """A body spinning freely at 50 rad/s (48 degrees per step at 60 Hz) stretches against the
    strain limit: the limit's pull is internal about the substep's start positions, so the spin
    stays (it lost 74 % in 2 s when the pull was balanced about the predicted positions)."""
    from factories import box_scene

    scene = box_scene(size=(0.6, 0.3, 0.3), spacing=0.05, n_clusters=8, seed=1)
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu", "solver.gravity": (0, 0, 0),
                                                          "material.stiffness": 1.0, "solver.substeps": substeps}))
    m = sim.state.topology.particle_mass.numpy()[: sim.particle_count].astype(np.float64)

    def angular_momentum():
        x, v = sim.positions().astype(np.float64), sim.velocities().astype(np.float64)
        c = (m[:, None] * x).sum(0) / m.sum()
        return (m[:, None] * np.cross(x - c, v)).sum(0)

    x = sim.positions().astype(np.float64)
    v = np.zeros((sim.model.particle_capacity, 3), np.float32)
    v[: len(x)] = np.cross([0.0, 0.0, 50.0], x - (m[:, None] * x).sum(0) / m.sum())
    sim.state.particle_qd.assign(v)
    L0 = angular_momentum()
    binds = 0
    for _ in range(120):
        sim.step()
        binds += sim.solver.last_substep_work()["strain_iterations"] > 0
    L1 = angular_momentum()
    assert binds > 60  # the strain limit works in most steps (the case this is about)
    assert abs(L1[2] - L0[2]) < 0.01 * abs(L0[2])
    assert np.linalg.norm(L1[:2]) < 0.01 * abs(L0[2])


#: Round-off constant K of the goal rotation's angle error per cluster and step, δθ = K eps32,
#: per device (see `test_anisotropic_spin_conserves_angular_momentum`): measured 0.96 on the
#: CPU with serial sums and 0.95 with CUDA's 128-lane tree order (CSM_CPU_BLOCKS=1,
#: `scripts/spin_roundoff.py`, 41 runs); taken as 1 on the CPU and 1.5 on CUDA, whose FMA
#: contraction and own SVD rounding were not measured there.
SPIN_ROUNDOFF_K = {"cpu": 1.0, "cuda": 1.5}
#: The spinning body's stiffness α and spin rate ω [rad/s].
SPIN_STIFFNESS, SPIN_RATE = 0.5, 2.0


@pytest.mark.parametrize("device", DEVICES)
def test_anisotropic_spin_conserves_angular_momentum(device):
    """A flat, elongated body with few (anisotropic) clusters spinning freely: the goal rotation
    is the best-matching rotation of each cluster, so goal forces exert no torque and L_z is
    conserved up to round-off. The bound is that round-off's (issue 24, bug 6):

    Each step, every cluster's goal rotation (the polar factor of its float32 A_pq, a block sum
    over its n_c = 74-195 memberships: serial on the CPU, a 128-lane tree on CUDA) is off by an
    angle δθ ≈ K eps32 (eps32 = 1.19e-7), which adds about α I_c δθ / h to the cluster's angular
    momentum (stiffness α = 0.5, h = dt = 1/60 s). Relative to L = I ω (ω = 2 rad/s) and with
    the C = 3 clusters' errors independent, a step changes L_z by ε ≈ (α / (h ω)) K eps32 / √C
    = 15 K eps32 / √3 ≈ 1.0e-6 K, of either sign. The body turns, so the rounding of successive
    steps decorrelates and n steps add as a random walk: σ_n = √n ε ≈ 5.7e-5 K at n = 3000.
    (N enters through n_c: a serial float32 sum's error grows like √n_c eps32 of its terms, a
    tree's like √log2(n_c); A_pq's terms have both signs, and either order stays within a few
    eps32 of the sum, so the order changes the realisation, not the scale.) Measured on the CPU
    (`scripts/spin_roundoff.py`, 41 runs whose initial velocities differ by one float32 ulp):
    the RMS drift grows like √n (checked every 300 steps), with K = 0.96 (serial sums) and
    K = 0.95 (CSM_CPU_BLOCKS=1: CUDA's tree order); worst of 41: 1.5e-4 and 1.2e-4. The H100's
    1.50e-4 (issue 24: 2.34e-5 of |L_z| = 0.156) is 2.7 σ at K = 1, as large as the CPU's own
    worst: round-off explains it, CUDA's order of sums no more than the CPU's; the former
    bound, 1e-4 of one run, sat at 1.8 σ and held on the CPU by the luck of one realisation.

    So: four runs one ulp apart, their RMS drift bounded at 3 σ_n with the device's K
    (`SPIN_ROUNDOFF_K`): under the random-walk model a false failure has probability about 3e-7
    (χ²_4 > 36). A torque from a wrong goal rotation (the reference's, DECISIONS.md 1: kinetic
    energy x47 in 3000 steps) changes L by order one, and a systematic bias, growing like n, is
    caught above about 6e-8 L per step."""
    steps, runs = 3000, 4
    drifts = []
    for run in range(runs):
        drift, e0, e1 = spin_drift(device, run, steps)
        drifts.append(drift)
        assert e1 <= 1.001 * e0  # no energy gain
    sigma = spin_roundoff_sigma(device, steps)
    rms = math.sqrt(np.mean(np.square(drifts)))
    print(f"angular momentum drift over {steps} steps: {drifts}, RMS {rms:.3g}, sigma model {sigma:.3g}")
    assert rms < 3.0 * sigma, (drifts, sigma)


def spin_drift(device: str, run: int = 0, steps: int = 3000) -> tuple[float, float, float]:
    """The spinning body of `test_anisotropic_spin_conserves_angular_momentum` (run 0 as built,
    run k > 0 with its initial velocities one float32 ulp off, seeded by k), stepped `steps`
    times: (relative change of L_z, kinetic energy before [J], after [J]).
    `scripts/spin_roundoff.py` measures the round-off constant K with it."""
    scene = box_scene(size=(0.6, 0.2, 0.1), spacing=0.05, n_clusters=3, seed=4)
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": device, "solver.gravity": (0, 0, 0),
                                                          "material.stiffness": SPIN_STIFFNESS}))
    m = sim.state.topology.particle_mass.numpy()[: sim.particle_count].astype(np.float64)

    def angular_momentum_and_energy():
        x, v = sim.positions().astype(np.float64), sim.velocities().astype(np.float64)
        c = (m[:, None] * x).sum(0) / m.sum()
        return (m[:, None] * np.cross(x - c, v)).sum(0), 0.5 * (m * (v * v).sum(1)).sum()

    x = sim.positions().astype(np.float64)
    v = np.zeros((sim.model.particle_capacity, 3), np.float32)
    v[: len(x)] = np.cross([0.0, 0.0, SPIN_RATE], x - (m[:, None] * x).sum(0) / m.sum())
    if run:  # (one ulp apart: another realisation of the same round-off)
        noise = np.random.default_rng(run).standard_normal((len(x), 3))
        v[: len(x)] *= (1.0 + np.finfo(np.float32).eps * noise).astype(np.float32)
    sim.state.particle_qd.assign(v)
    L0, E0 = angular_momentum_and_energy()
    for _ in range(steps):
        sim.step()
    L1, E1 = angular_momentum_and_energy()
    return float((L1[2] - L0[2]) / abs(L0[2])), float(E0), float(E1)


def spin_roundoff_sigma(device: str, steps: int, k: float | None = None) -> float:
    """σ_n of the docstring above: √n (α / (h ω)) K eps32 / √C for the spinning body (K: the
    device's `SPIN_ROUNDOFF_K` unless given)."""
    if k is None:
        k = SPIN_ROUNDOFF_K["cuda" if device.startswith("cuda") else "cpu"]
    h, clusters = 1.0 / 60.0, 3  # (the default solver.dt; the scene's clusters)
    return math.sqrt(steps) * SPIN_STIFFNESS / (h * SPIN_RATE) * k * float(np.finfo(np.float32).eps) / math.sqrt(clusters)
