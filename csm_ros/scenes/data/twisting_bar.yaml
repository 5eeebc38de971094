# A plastic bar twisted by its two ends: twisting planes hold the particles beyond x = +-0.7 m
# and turn them in opposite senses about the bar's axis at 0.3 rad/s for 10 s (3 rad in all);
# the middle flows plastically and keeps its twist when the grips let go. No fracture, no
# gravity. Mirrors the reference cubeTwistPlastic2.json (2 x 0.4 x 0.4 m bar, 5317 particles,
# 40 clusters r = 0.15 m, nu 1, yield 0, hardening 0.005, alpha 1, omega 0.3, 8 iterations,
# maxStretch 0.5, damping 0.1); the bar here is sampled procedurally.
name: twisting_bar
description: plastic bar twisted by two counter-rotating grips at 0.3 rad/s; no fracture
params:
  solver.dt: 0.016666666666666666
  solver.constraint_iterations: 2
  solver.relaxation: 0.3
  solver.gravity: [0.0, 0.0, 0.0]
  material.stiffness: 1.0
  material.damping: 0.1
  material.max_stretch: 0.5
  material.yield: 0.0
  material.flow_rate: 1.0
  material.hardening: 0.005
  fracture.enabled: false
bodies:
  - name: bar
    shape: {type: bar, size: [2.0, 0.4, 0.4]}
    count: 5317
    seed: 0
    mass: 0.1
    clustering: {n_clusters: 40, neighbor_radius: 0.15, kernel: invsq, algorithm: fuzzy, seed: 0}
interactions:
  - {type: twisting_plane, name: right_grip, normal: [1, 0, 0], offset: 0.7, angular_velocity: 0.3,
     width: 1.0, lifetime: 10.0}
  - {type: twisting_plane, name: left_grip, normal: [-1, 0, 0], offset: 0.7, angular_velocity: 0.3,
     width: 1.0, lifetime: 10.0}
