"""Contact: `collisions` (between bodies and fragments), `particle_grid` (the spatial hash),
`colliders` (kinematic robot shapes and their wrenches), `reference_collisions` (the
reference_2016 profile's cluster-proxy self-collision)."""
