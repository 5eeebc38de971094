"""Warp kernels and functions, one module per concern.

- `active`: indices of the live particle / cluster counts (`state.topology.active`) the step's kernels
  read to skip the rows past them (they launch over the buffer capacities).
- `linalg`: polar decomposition and 3x3 helpers (`@wp.func`).
- `reductions`: block-wide sums over a cluster's members and `launch_per_cluster` (one thread
  block per cluster), used by every cluster kernel.
- `shape_matching`: per-cluster matching pass, the per-particle goal/integration gather and the
  per-upload rest sums of every cluster.
- `plasticity`: the plastic flow update of one cluster (`@wp.func`).
- `strain_limit`: the strain-limiting Jacobi iteration (cluster pass + particle gather).
- `integrate`: end of a substep (velocity from positions, plane contacts, plastic commit).
- `contact`: planes, cylinders and projectiles against particles.
- `particle_grid` and `collision`: the contact grid, the broad phase and the particle contacts.
- `fracture`: fracture detection; `grips`: grip planes; `impulse`: commanded impulses.
- `tables`: the device tables of the interactions; `output`: the published per-particle fields.
- `depth`: the virtual depth camera (particles splatted as spheres); `surface`: the surface
  particles of each fragment (the surface-only cloud). Both run outside the step
  (`csm_ros/solver/sensors`).
"""
