"""Which stages a step runs: assembled from the scene and the parameters.

Only what the scene needs: no plastic flow or commit when plasticity is off, no strain
limiting with zero iterations, no grip pass without grips, no contact loops without planes or
cylinders, no projectile stage without projectiles, no collision stage for a single unbroken
body (or with ``contact.collisions`` off), no fracture detection when fracture is off. `force_all` turns every
stage on (`Solver.ALL_STAGES`, set by the pruning benchmark's solver subclass). Profile
``reference_2016`` replaces the collision stage between pieces by the reference's cluster-proxy
self-collision (`self_collisions`, on with ``contact.collisions``).
"""

from __future__ import annotations

from dataclasses import dataclass

from csm_ros.spec.params import fracture_enabled, plasticity_enabled


@dataclass(frozen=True)
class Pipeline:
    plastic: bool
    strain_limit: bool
    grips: bool
    obstacles: bool
    projectiles: bool
    collisions: bool
    fracture: bool
    self_collisions: bool = False

    @property
    def stages(self) -> tuple[str, ...]:
        """Names of the stages a step runs, in order: those of a substep
        (`substep.substep_stages`), then ``fracture``."""
        from csm_ros.solver.step.substep import substep_stages

        names: list[str] = []
        for stage in substep_stages(self, clusters=True, reference=False, colliders=False, fracture_in_substep=False):
            if stage.name is not None and stage.name not in names:
                names.append(stage.name)
        return tuple(names + (["fracture"] if self.fracture else []))


def build_pipeline(params, counts: tuple[int, int, int, int], pieces: int = 1, force_all: bool = False, *,
                   plastic: bool | None = None, fracture: bool | None = None) -> Pipeline:
    """Stages for `params`, the interaction `counts` (grips, planes, cylinders, projectiles) and
    the number of separate `pieces` (bodies or fragments) that can collide. `plastic` /
    `fracture` (default: from `params`) say whether any body's own material needs the stage."""
    if force_all:
        return Pipeline(True, True, True, True, True, True, True)
    grips, planes, cylinders, projectiles = counts
    reference = params.solver_profile == "reference_2016"
    return Pipeline(
        plastic=plasticity_enabled(params) if plastic is None else plastic,
        strain_limit=params.solver_constraint_iterations > 0,
        grips=grips > 0,
        obstacles=planes + cylinders > 0,
        projectiles=projectiles > 0,
        collisions=bool(params.contact_collisions) and pieces > 1 and not reference,
        fracture=fracture_enabled(params) if fracture is None else fracture,
        self_collisions=bool(params.contact_collisions) and reference,
    )
