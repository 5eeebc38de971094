"""Per-body materials: the material and toughness of every body as one small device table.

A body's material is the global parameters (`SimParams`) overridden by the body's own
``material:`` entries (`BodySpec.material`), so tuning ``material.stiffness`` at runtime changes
every body that does not set its own value. Kernels read the row of a cluster's body
(`TopologyArrays.cluster_body`) or of a particle's body (`TopologyArrays.particle_body`).
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from .params import BODY_PARAMS, apply_overrides, fracture_enabled, plasticity_enabled

#: One row per body: [stiffness, damping, max_stretch, yield, flow_rate, hardening, toughness, pad].
MaterialRow = wp.types.vector(length=8, dtype=wp.float32)
STIFFNESS, DAMPING, MAX_STRETCH, YIELD, FLOW_RATE, HARDENING, TOUGHNESS = (wp.constant(i) for i in range(7))

__all__ = ["BODY_PARAMS", "MaterialRow", "MaterialTable", "body_params", "material_rows"]


def body_params(params, overrides: list[dict]) -> list:
    """The effective `SimParams` of every body."""
    return [apply_overrides(params, o) if o else params for o in overrides] or [params]


def material_rows(per_body: list) -> np.ndarray:
    """float32 [B, 8] rows of `MaterialRow`; a body without plastic flow gets flow rate 0 and
    a body that cannot fracture toughness +inf (so the kernels need no extra flags)."""
    rows = np.zeros((len(per_body), 8), np.float32)
    for b, p in enumerate(per_body):
        plastic = plasticity_enabled(p)
        rows[b, :7] = (p.material_stiffness, p.material_damping, p.material_max_stretch,
                       p.material_yield if plastic else math.inf, p.material_flow_rate if plastic else 0.0,
                       p.material_hardening, p.fracture_toughness if fracture_enabled(p) else math.inf)
    return rows


class MaterialTable:
    """The device table (`rows`: MaterialRow [B]) and what the pipeline needs to know of it."""

    def __init__(self, device, overrides: list[dict]):
        self.device = device
        self.overrides = [dict(o or {}) for o in overrides]
        self.rows = None
        self.plastic = False
        self.fracture = False

    def update(self, params) -> None:
        per_body = body_params(params, self.overrides)
        self.plastic = any(plasticity_enabled(p) for p in per_body)
        self.fracture = any(fracture_enabled(p) for p in per_body)
        self.rows = wp.array(material_rows(per_body), dtype=MaterialRow, device=self.device)
