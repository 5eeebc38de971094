"""Which stages a step runs: assembled from the scene and the parameters.

Only what the scene needs: no plastic flow or commit when plasticity is off, no strain
limiting with zero iterations, no contact passes without planes, no projectile stage
without projectiles, no fracture detection when fracture is off. `force_all` turns every
stage on (used by the benchmark to measure what pruning saves).
"""

from __future__ import annotations

from dataclasses import dataclass

from .params import fracture_enabled, plasticity_enabled


@dataclass(frozen=True)
class Pipeline:
    plastic: bool
    strain_limit: bool
    planes: bool
    projectiles: bool
    fracture: bool

    @property
    def stages(self) -> tuple[str, ...]:
        names = ["match_clusters", "integrate_goals"]
        if self.strain_limit:
            names += ["strain_limit"]
        names += ["finish_substep"]
        if self.projectiles:
            names += ["projectiles"]
        if self.plastic:
            names += ["commit_plastic"]
        if self.fracture:
            names += ["fracture"]
        return tuple(names)


def build_pipeline(params, plane_count: int, projectile_count: int, force_all: bool = False) -> Pipeline:
    if force_all:
        return Pipeline(True, True, True, True, True)
    return Pipeline(
        plastic=plasticity_enabled(params),
        strain_limit=params.solver_constraint_iterations > 0,
        planes=plane_count > 0,
        projectiles=projectile_count > 0,
        fracture=fracture_enabled(params),
    )
