"""Per-body materials: the material and toughness of every body as one small device table.

A body's material is the global parameters (`SimParams`) overridden by the body's own
``material:`` entries (`BodySpec.material`), so tuning ``material.stiffness`` at runtime changes
every body that does not set its own value. Kernels read the row of a cluster's body
(`TopologyArrays.cluster_body`) or of a particle's body (`TopologyArrays.particle_body`).

Stiffness and damping are given per ``material.rate_step`` (1/60 s unless a scene says
otherwise) and the rows hold their values for the substep h = dt / substeps, converted so that
the material, not the step, sets the motion (`substep_stiffness`, `substep_damping`): at
h = rate_step they are the given values; at a shorter h a body oscillates at the same
frequency and loses velocity at the same rate per second, so halving dt or doubling substeps
converges to one motion, and a change of dt while running keeps the velocities meaningful.
"""

from __future__ import annotations

import math

import numpy as np

from csm_ros.spec.params import BODY_PARAMS, apply_overrides, fracture_enabled, plasticity_enabled

__all__ = ["BODY_PARAMS", "body_params", "material_rows", "substep_damping", "substep_ratio", "substep_stiffness"]


def substep_stiffness(alpha: float, ratio: float) -> float:
    """Shape-matching stiffness for a substep of `ratio` x the rate step.

    One substep of ``v += (alpha/h)(g - x); x += h v`` is, for a goal at rest, the symplectic
    Euler step of an oscillator with ``cos(theta) = 1 - alpha/2`` per step, theta the phase
    advance. The same frequency at another step length advances ``ratio * theta``, so
    ``alpha_h = 2 (1 - cos(ratio * theta))``: exact at ratio 1, ``~ theta^2 ratio^2`` for short
    substeps (a spring of fixed stiffness per unit mass), capped at the quarter period
    (alpha_h <= 2) for substeps too long to resolve the oscillation."""
    if alpha <= 0.0:
        return 0.0
    theta = math.acos(1.0 - 0.5 * min(alpha, 2.0))
    return 2.0 * (1.0 - math.cos(min(ratio * theta, 0.5 * math.pi)))


def substep_damping(damping: float, ratio: float) -> float:
    """Damping fraction for a substep of `ratio` x the rate step: the same fraction of the
    relative velocity is left after one rate step, ``1 - (1 - damping) ** ratio``."""
    if damping >= 1.0:
        return 1.0
    return 1.0 - (1.0 - damping) ** ratio


def substep_ratio(params) -> float:
    """Substep length h = dt / substeps relative to ``material.rate_step``."""
    return float(params.solver_dt) / int(params.solver_substeps) / float(params.material_rate_step)


def body_params(params, overrides: list[dict]) -> list:
    """The effective `SimParams` of every body."""
    return [apply_overrides(params, o) if o else params for o in overrides] or [params]


def fracture_possible(params, overrides: list[dict]) -> bool:
    """Whether any body can fracture with `params` and its own `overrides`."""
    return any(fracture_enabled(p) for p in body_params(params, overrides))


def material_rows(per_body: list) -> np.ndarray:
    """float64 [B, 8] rows of `kernels.material_row.MaterialRow` for the substep ``solver.dt / solver.substeps`` of
    each body's parameters (stiffness and damping converted to it); a body without plastic flow
    gets flow rate 0 and a body that cannot fracture toughness +inf (so the kernels need no
    extra flags). Flow rate and hardening stay per rate step: the kernels scale them by
    `substep_ratio`."""
    rows = np.zeros((len(per_body), 8), np.float64)
    for b, p in enumerate(per_body):
        plastic = plasticity_enabled(p)
        ratio = substep_ratio(p)
        rows[b, :7] = (substep_stiffness(p.material_stiffness, ratio), substep_damping(p.material_damping, ratio),
                       p.material_max_stretch,
                       p.material_yield if plastic else math.inf, p.material_flow_rate if plastic else 0.0,
                       p.material_hardening, p.fracture_toughness if fracture_enabled(p) else math.inf)
    return rows
