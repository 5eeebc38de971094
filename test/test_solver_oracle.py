"""The Warp step matches the NumPy float64 oracle (ALGORITHM.md sections 5-8, no fracture)."""

import numpy as np
import pytest

from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.oracles.step import OracleState, oracle_step
from factories import box_scene, ground

CASES = {
    "elastic": {},
    "elastic_substeps_damped": {"solver.substeps": 3, "material.damping": 0.3, "material.stiffness": 0.7},
    "plastic": {"material.yield": 0.01, "material.flow_rate": 0.5, "material.hardening": 0.2},
    "tight_strain_limit": {"material.max_stretch": 0.01, "solver.constraint_iterations": 6,
                           "solver.relaxation": 0.5},
    "ground_contact": {"contact.friction": 0.3, "contact.restitution": 0.2},
}
#: The same cases with the 2016 reference's step (docs/PROFILES.md), followed by the oracle on
#: its own terms.
CASES.update({f"reference_2016_{name}": {**over, "solver.profile": "reference_2016"}
              for name, over in list(CASES.items())})


def _devices():
    import warp as wp

    wp.init()
    return ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


#: Positions after one step and after three, relative: float32 rounding (the oracle contract),
#: and in float64 precision the same kernels to round-off of double.
TOLERANCES = {"float32": ((1, 1e-5), (3, 1e-4)), "float64": ((1, 1e-11), (3, 1e-10))}


@pytest.mark.parametrize("device", _devices())
@pytest.mark.parametrize("case", list(CASES))
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("precision", list(TOLERANCES))
def test_warp_step_matches_oracle(case, seed, device, precision):
    planes = [ground(-0.12)] if case.endswith("ground_contact") else []
    scene = box_scene(seed=seed, n_clusters=6, planes=planes)
    params = scene_params(scene, overrides={"solver.device": device, "solver.precision": precision, **CASES[case]})
    sim = Simulation(scene, params)
    rng = np.random.default_rng(100 + seed)
    # a random smooth deformation plus noise and a random velocity field
    x0 = sim.positions().astype(np.float64)
    a = np.eye(3) + 0.15 * rng.standard_normal((3, 3))
    x = x0 @ a.T + 0.01 * rng.standard_normal(x0.shape)
    v = 0.5 * rng.standard_normal(x0.shape)
    real = sim.model.precision.np_real
    sim.state.particle_q.assign(np.vstack([x, np.zeros((sim.model.particle_capacity - len(x), 3))]).astype(real))
    sim.state.particle_qd.assign(np.vstack([v, np.zeros((sim.model.particle_capacity - len(v), 3))]).astype(real))
    topo = sim.state.topology.host()
    ref = OracleState.initial(topo, x=x.astype(real), v=v.astype(real))
    oracle_planes = [(np.asarray(p.normal, float), float(p.offset)) for p in planes]
    for n_steps, tol in TOLERANCES[precision]:
        while sim.step_count < n_steps:
            sim.step()
            ref = oracle_step(topo, ref, params, planes=oracle_planes)
        scale = np.abs(ref.x).max()
        err_x = np.abs(sim.positions() - ref.x).max() / scale
        vscale = max(np.abs(ref.v).max(), 1e-9)
        err_v = np.abs(sim.velocities() - ref.v).max() / vscale
        assert err_x < tol, f"after {n_steps} step(s) positions differ by {err_x:.2e} relative"
        # velocities are position changes over h = dt / substeps: float32 rounding (and strain-limit
        # thresholds crossed on one side only) weigh 1/h more in them
        vtol = 10 * tol * int(params.solver_substeps)
        assert err_v < vtol, f"after {n_steps} step(s) velocities differ by {err_v:.2e} relative"
    if params.material_flow_rate > 0:
        fp = sim.state.cluster_fp.numpy()[: topo.cluster_count]
        assert not np.allclose(ref.fp, np.eye(3), atol=1e-3), "the plastic case must actually flow"
        if params.solver_profile == "reference_2016":  # its left factor is any rotation (signs of V):
            fp, ref.fp = np.swapaxes(fp, 1, 2) @ fp, np.swapaxes(ref.fp, 1, 2) @ ref.fp  # compare F^pT F^p
        assert np.abs(fp - ref.fp).max() < (1e-4 if precision == "float32" else 1e-9)
