"""The step's parameter row the kernels read (`StepRow`) and the index of each column.

With the per-body `material_row.MaterialRow` table it is the one route by which parameters
reach the kernels (`data/device_params.DeviceParams`): a device array of one row, rewritten in
place when a parameter changes, so a captured step keeps replaying with the new values instead
of being captured again. Columns: substep length h [s] and 1 / h [1/s], step length dt [s], h over
material.rate_step [1] (1 in reference_2016), gravity [m/s^2] (3), contact friction and
restitution [1], strain-limiting relaxation [1], toughness boost [1] and falloff [1/s] of new
halves, whether a cluster that just split waits a step before it can split again (0/1).
"""

import warp as wp

#: One row (a device array of length 1), in the solver's precision (`csm_ros.solver.data.precision`).
StepRow = wp.types.vector(length=13, dtype=float)
(SUB_H, INV_H, STEP_DT, DT_RATIO, GRAVITY, _GY, _GZ, FRICTION, RESTITUTION, RELAXATION, TOUGHNESS_BOOST,
 TOUGHNESS_FALLOFF, DELAY_REPEATED) = (wp.constant(i) for i in range(13))


@wp.func
def substep_inv_h_vel(row: StepRow, first: int, last_inv_h: wp.array(dtype=float)):
    """1 / the length [1/s] position corrections of a substep are divided by to give velocity:
    1 / h, except in the first substep of a step after a longer substep (a shorter dt), whose
    corrections built up over the longer one: 1 / that length (`last_inv_h`, written by
    `integrate.advance_time`; +inf before the first step)."""
    if first != 0:
        return wp.min(row[INV_H], last_inv_h[0])
    return row[INV_H]


@wp.func
def row_gravity(row: StepRow):
    """Gravity [m/s^2] of a step row."""
    return wp.vec3(row[GRAVITY], row[GRAVITY + 1], row[GRAVITY + 2])
