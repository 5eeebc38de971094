"""The NumPy float64 oracles the Warp kernels are tested against: `step` (one clustered shape
matching time step, no fracture) and `depth` (the virtual depth camera, every ray against every
sphere)."""
