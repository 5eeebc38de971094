"""Warp kernels and functions, one module per concern.

- `active`: indices of the live particle / cluster counts (`Model.active`) the step's kernels
  read to skip the rows past them (they launch over the buffer capacities).
- `linalg`: polar decomposition and 3x3 helpers (`@wp.func`).
- `reductions`: block-wide sums over a cluster's members and `launch_per_cluster` (one thread
  block per cluster), used by every cluster kernel.
- `shape_matching`: per-cluster matching pass and the per-particle goal/integration gather.
- `plasticity`: the plastic flow update of one cluster (`@wp.func`).
- `strain_limit`: the strain-limiting Jacobi iteration (cluster pass + particle gather).
- `integrate`: end of a substep (velocity from positions, plane contacts, plastic commit).
- `interactions`: impulses and other commands applied between steps.
"""
