"""The parameters the kernels read, on the device: the one route from `SimParams` to the kernels.

Two small device tables, written in place (`DeviceParams.update`) whenever a parameter changes:

* ``materials``: one `kernels.material_row.MaterialRow` per body (`materials.material_rows`:
  the global material parameters overridden by the body's own, stiffness and damping converted
  to the substep);
* ``step``: one `kernels.step_row.StepRow` (`step_row`: substep and step length, gravity,
  contact coefficients, relaxation, the fracture stage's toughness settings).

A kernel takes the tables as arrays and reads the columns it needs, so a captured step keeps
replaying after a change of any of these values: only parameters that change what the step
records (all but `LIVE`: substeps, iterations, the profile, precision, device, threads, and
whatever changes the stage list) make the solver capture it again.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from csm_ros.solver.data.materials import body_params, fracture_possible, material_rows, substep_ratio
from csm_ros.solver.data.precision import SINGLE
from csm_ros.spec.params import PARAM_SPECS, plasticity_enabled

#: Parameters a running simulation takes without capturing its step again: those the kernels
#: read from the device rows, and those the step does not read at all (host-side settings, the
#: node's output, camera and command settings). A change of any other parameter, or one that
#: changes the stage list (`pipeline.build_pipeline`: plasticity or fracture switched on or off),
#: makes the solver capture the step again (`structure_changed`).
LIVE = frozenset(
    {f"material.{k}" for k in ("stiffness", "damping", "rate_step", "max_stretch", "yield", "flow_rate", "hardening")}
    | {"fracture.toughness", "fracture.toughness_boost", "fracture.toughness_falloff", "fracture.delay_repeated",
       "solver.relaxation", "solver.dt", "solver.gravity", "contact.friction", "contact.restitution",
       "solver.realtime_factor", "solver.checkpoint_interval", "projectile.radius", "projectile.lifetime",
       "projectile.momentum_scale", "impulse.radius"}
    | {spec.name for spec in PARAM_SPECS if spec.name.split(".")[0] in ("output", "camera", "commands", "colliders",
                                                                         "collider_poses")})


def step_row(params) -> np.ndarray:
    """float64 [13]: the `kernels.step_row.StepRow` of `params`."""
    from csm_ros.solver.kernels.profile import REFERENCE_2016, profile_code  # noqa: PLC0415

    h = float(params.solver_dt) / int(params.solver_substeps)
    reference = profile_code(params) == REFERENCE_2016
    return np.array([h, 1.0 / h, float(params.solver_dt), 1.0 if reference else substep_ratio(params),
                     *(float(g) for g in params.solver_gravity), float(params.contact_friction),
                     float(params.contact_restitution), float(params.solver_relaxation),
                     float(params.fracture_toughness_boost), float(params.fracture_toughness_falloff),
                     1.0 if params.fracture_delay_repeated else 0.0], np.float64)


def structure_changed(old, new) -> bool:
    """Whether going from parameters `old` to `new` changes one that is not `LIVE`."""
    return any(old.get(spec.name) != new.get(spec.name) for spec in PARAM_SPECS if spec.name not in LIVE)


class DeviceParams:
    """The device tables (`materials`: MaterialRow [B]; `step`: StepRow [1]) and what the
    pipeline needs to know of them (`plastic`, `fracture`: whether any body has plastic flow or
    can fracture)."""

    def __init__(self, device, overrides: list[dict], precision=SINGLE):
        self.device = device
        self.precision = precision
        self.overrides = [dict(o or {}) for o in overrides]
        self.materials = None
        self.step = None
        self.plastic = False
        self.fracture = False

    def update(self, params) -> bool:
        """Write both tables for `params` (in place: stream-ordered copies, so the steps already
        launched read the old values and the next ones the new). Returns True when an array was
        allocated (the first time: the captured step must be recorded then)."""
        per_body = body_params(params, self.overrides)
        self.plastic = any(plasticity_enabled(p) for p in per_body)
        self.fracture = fracture_possible(params, self.overrides)
        mat = self.precision.kernels("material_row").MaterialRow
        row = self.precision.kernels("step_row").StepRow
        rows = material_rows(per_body).astype(self.precision.np_real)
        step = step_row(params).astype(self.precision.np_real)[None, :]
        fresh = self.materials is None or self.materials.shape[0] != rows.shape[0]
        if fresh:
            self.materials = wp.array(rows, dtype=mat, device=self.device)
            self.step = wp.array(step, dtype=row, device=self.device)
            return True
        wp.copy(self.materials, wp.array(rows, dtype=mat, device="cpu"))
        wp.copy(self.step, wp.array(step, dtype=row, device="cpu"))
        return False


__all__ = ["LIVE", "DeviceParams", "step_row", "structure_changed"]
