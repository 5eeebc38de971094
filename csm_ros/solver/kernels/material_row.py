"""The per-body material row the kernels read (`MaterialRow`) and the index of each column."""

import warp as wp

#: One row per body: [stiffness, damping, max_stretch, yield, flow_rate, hardening, toughness, pad]
#: in the solver's precision (`csm_ros.solver.data.precision`).
MaterialRow = wp.types.vector(length=8, dtype=float)
STIFFNESS, DAMPING, MAX_STRETCH, YIELD, FLOW_RATE, HARDENING, TOUGHNESS = (wp.constant(i) for i in range(7))
