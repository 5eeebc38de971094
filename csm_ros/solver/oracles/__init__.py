"""The NumPy float64 oracles the Warp kernels are tested against: `step` (one clustered shape
matching time step, no fracture)."""
