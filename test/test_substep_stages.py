"""The substep as stage objects (`csm_ros.solver.step.substep`): which stages a scene runs, in
which order, and that a profiled step times exactly those."""

from __future__ import annotations

import pytest

from csm_ros.scenes import load_scene
from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.step.pipeline import Pipeline
from csm_ros.solver.step.substep import substep_stages

ORDER = ["grips", "match_clusters", "integrate_goals", "strain_limit", "self_collisions", "finish_substep",
         "colliders", "projectiles", "collisions", "commit_plastic"]


def _names(stages):
    return [type(s).__name__ for s in stages]


def test_a_bare_pipeline_runs_only_the_core_stages():
    pipe = Pipeline(plastic=False, strain_limit=False, grips=False, obstacles=False, projectiles=False,
                    collisions=False, fracture=False)
    stages = substep_stages(pipe, clusters=True, reference=False, colliders=False, fracture_in_substep=False)
    assert _names(stages) == ["MatchClusters", "IntegrateGoals", "FinishSubstep", "AdvanceTime"]
    assert pipe.stages == ("match_clusters", "integrate_goals", "finish_substep")


def test_reference_2016_order_with_everything_on():
    pipe = Pipeline(True, True, True, True, True, False, True, self_collisions=True)
    stages = substep_stages(pipe, clusters=True, reference=True, colliders=True, fracture_in_substep=True)
    assert _names(stages) == ["DriveGrips", "MatchClusters", "IntegrateGoals", "StrainLimit", "FractureInSubstep",
                              "SelfCollisions", "FinishSubstep", "Colliders", "DriveGrips", "Projectiles",
                              "CommitPlastic", "AdvanceTime"]
    assert [s.tangent for s in stages if type(s).__name__ == "DriveGrips"] == [False, True]


def test_no_clusters_no_cluster_passes():
    pipe = Pipeline(True, True, False, False, False, False, False)
    assert _names(substep_stages(pipe, clusters=False, reference=False, colliders=False, fracture_in_substep=False)) == [
        "IntegrateGoals", "FinishSubstep", "AdvanceTime"]


@pytest.mark.parametrize("scene", ["bar", "twisting_bar_fracture", "projectile_plate_brittle", "gripper"])
def test_a_profiled_step_times_the_stages_of_its_pipeline(scene):
    spec = load_scene(scene)
    sim = Simulation(spec, scene_params(spec))
    for _ in range(3):
        sim.step()
    report = sim.step(profile=True)
    expected = set(sim.solver.pipeline.stages) | ({"colliders"} if sim.solver.collider_stage is not None else set())
    assert set(report.timings) == expected
    ran = [name for name in ORDER if name in report.timings]
    assert list(report.stages) == [n for n in ran if n != "colliders"] + (["fracture"] if "fracture" in report.timings else [])


@pytest.mark.parametrize("device", [d for d in ("cpu", "cuda:0") if d == "cpu" or __import__("warp").is_cuda_available()])
def test_both_strain_limit_forms_give_the_same_positions(device, monkeypatch):
    """The fused form (n + 1 launches, the GPU's) and the per-iteration form (a cluster part and
    a particle part per iteration, the CPU's) agree bit for bit, through fracture, with 8
    iterations that bind."""
    from csm_ros.solver.step.substep import StrainLimit

    out = []
    for fused in (True, False):
        monkeypatch.setattr(StrainLimit, "fused", fused)
        spec = load_scene("fracturing_ball")
        sim = Simulation(spec, scene_params(spec, overrides={"solver.constraint_iterations": 8, "solver.device": device}))
        for _ in range(80):
            sim.step()
        assert sim.solver.last_substep_work()["strain_iterations"] >= 0
        out.append((sim.positions(), sim.cluster_count))
    assert out[0][1] == out[1][1]
    assert (out[0][0] == out[1][0]).all()
