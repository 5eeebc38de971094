"""End of a substep: velocities from the corrected positions, obstacle contacts, plastic commit."""

import warp as wp

from .active import CLUSTERS, PARTICLES
from .contact import cylinder_contacts, plane_contacts
from .profile import REFERENCE_2016
from .step_row import FRICTION, INV_H, RESTITUTION, SUB_H, StepRow, substep_inv_h_vel
from .tables import CylinderTable, PlaneTable


@wp.kernel
def finish_substep(
    active: wp.array(dtype=int),
    x_src: wp.array(dtype=wp.vec3),
    x_correction: wp.array(dtype=wp.vec3),
    particle_flags: wp.array(dtype=int),
    step: wp.array(dtype=StepRow),
    first: int,
    last_inv_h: wp.array(dtype=float),
    sim_time: wp.array(dtype=float),
    planes: PlaneTable,
    cylinders: CylinderTable,
    profile: int,
    # outputs
    x: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """S7 + S13 obstacles (decision 8): v += (strain-limiting displacement)/h, which equals
    (x - x_old)/h without its float32 round-off; then planes (at the end-of-substep time;
    profile reference_2016: at the start-of-step time, as its grips) and cylinders, see
    `kernels/contact.py`. h, friction and restitution from the step row; `first`: the step's
    first substep (`step_row.substep_inv_h_vel`)."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    row = step[0]
    friction = row[FRICTION]
    restitution = row[RESTITUTION]
    xp = x_src[p]
    vp = v[p] + x_correction[p] * substep_inv_h_vel(row, first, last_inv_h)
    time = sim_time[0] + row[SUB_H]
    if profile == REFERENCE_2016:
        time = sim_time[0]
    xp, vp = plane_contacts(profile, xp, vp, particle_flags[p], time, planes, friction, restitution)
    xp, vp = cylinder_contacts(xp, vp, cylinders, friction, restitution, profile)
    x[p] = xp
    v[p] = vp


@wp.kernel
def correction_velocity(
    active: wp.array(dtype=int),
    step: wp.array(dtype=StepRow),
    first: int,
    last_inv_h: wp.array(dtype=float),
    # in/out
    x_correction: wp.array(dtype=wp.vec3),
    v: wp.array(dtype=wp.vec3),
):
    """S7 alone (profile reference_2016 before its fracture stage): v += (strain-limiting
    displacement)/h (h as `finish_substep`'s), and the displacement consumed (zeroed), so
    `finish_substep` adds nothing."""
    p = wp.tid()
    if p >= active[PARTICLES]:
        return
    v[p] = v[p] + x_correction[p] * substep_inv_h_vel(step[0], first, last_inv_h)
    x_correction[p] = wp.vec3(0.0)


@wp.kernel
def commit_plastic(
    active: wp.array(dtype=int),
    fp_new: wp.array(dtype=wp.mat33),
    hardening_new: wp.array(dtype=float),
    fp: wp.array(dtype=wp.mat33),
    hardening_state: wp.array(dtype=float),
):
    """S14: F^p and the hardening variable take the values computed in the matching pass."""
    c = wp.tid()
    if c >= active[CLUSTERS]:
        return
    fp[c] = fp_new[c]
    hardening_state[c] = hardening_new[c]


@wp.kernel
def advance_time(sim_time: wp.array(dtype=float), step: wp.array(dtype=StepRow), last_inv_h: wp.array(dtype=float)):
    """The device clock [s] (one thread): sim_time[0] += h; last_inv_h[0] = 1 / h [1/s] (what
    the next step's first substep compares with, `step_row.substep_inv_h_vel`)."""
    sim_time[0] = sim_time[0] + step[0][SUB_H]
    last_inv_h[0] = step[0][INV_H]
