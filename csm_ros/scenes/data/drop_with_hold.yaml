# A hollow ball dropped onto a bar held at both ends: the 2 x 0.4 x 0.4 m bar (5317 particles)
# is held beyond x = +-0.7 m by two fixed grips (moving planes with speed 0); a spherical shell
# (outer radius 0.5 m, inner 0.4 m, 5098 particles) starts at y = 1.5 m, falls under gravity
# -1 m/s^2 and lands on the middle of the soft bar, which sags under it. Elastic, no fracture.
# 2 substeps (see the README's contact notes).
# Mirrors the reference dropWithHold.json (30 clusters r = 0.25 m per body, alpha 0.2, omega 0.3,
# 8 iterations, maxStretch 0.1, damping 0.1); both bodies here are sampled procedurally.
name: drop_with_hold
description: hollow ball dropped onto a soft bar held at both ends; the bar sags under it
params:
  solver.dt: 0.016666666666666666
  solver.substeps: 2
  material.rate_step: 0.008333333333333333   # materials defined per substep (1/120 s)
  solver.constraint_iterations: 8
  solver.relaxation: 0.3
  solver.gravity: [0.0, -1.0, 0.0]
  material.stiffness: 0.2
  material.damping: 0.1
  material.max_stretch: 0.1
  material.flow_rate: 0.0
  fracture.enabled: false
bodies:
  - name: bar
    shape: {type: bar, size: [2.0, 0.4, 0.4]}
    count: 5317
    seed: 0
    mass: 0.1
    clustering: {n_clusters: 30, neighbor_radius: 0.25, kernel: invsq, algorithm: fuzzy, seed: 0}
  - name: ball
    shape: {type: shell, inner: 0.4, outer: 0.5}
    count: 5098
    seed: 1
    center: [0.0, 1.5, 0.0]
    mass: 0.1
    clustering: {n_clusters: 30, neighbor_radius: 0.25, kernel: invsq, algorithm: fuzzy, seed: 0}
interactions:
  - {type: moving_plane, name: right_grip, normal: [1, 0, 0], offset: 0.7, velocity: 0.0}
  - {type: moving_plane, name: left_grip, normal: [-1, 0, 0], offset: 0.7, velocity: 0.0}
