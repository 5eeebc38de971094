# The twisting bar with ductile fracture: the same 2 x 0.4 x 0.4 m plastic bar twisted by two
# counter-rotating grips (x = +-0.7 m, 0.3 rad/s, 10 s), now with a low toughness (0.0045), so
# the twisted middle tears apart (two large pieces and debris by 7 s; each grip keeps the bar
# out to |x| ~ 0.1-0.4 m). Toughness 0.004-0.005 tears it for clustering seeds 0-4; at 0.006 the
# bar of seed 0 only sheds chips. Mirrors the reference cubeTwistPlasticFracture.json (5317
# particles, 50 clusters r = 0.1875 m, toughness 0.03, boost 3, falloff 0.05, damping 0.5,
# hardening 0.01; its toughness never fractures this bar); the bar here is sampled procedurally.
name: twisting_bar_fracture
description: plastic bar twisted by two counter-rotating grips until it tears
params:
  solver.dt: 0.016666666666666666
  solver.constraint_iterations: 8
  solver.relaxation: 0.3
  solver.gravity: [0.0, 0.0, 0.0]
  material.stiffness: 1.0
  material.damping: 0.5
  material.max_stretch: 0.5
  material.yield: 0.0
  material.flow_rate: 1.0
  material.hardening: 0.01
  fracture.enabled: true
  fracture.toughness: 0.0045
  fracture.toughness_boost: 3.0
  fracture.toughness_falloff: 0.05
bodies:
  - name: bar
    shape: {type: bar, size: [2.0, 0.4, 0.4]}
    count: 5317
    seed: 0
    mass: 0.1
    clustering: {n_clusters: 50, neighbor_radius: 0.1875, kernel: invsq, algorithm: fuzzy, seed: 0}
interactions:
  - {type: twisting_plane, name: right_grip, normal: [1, 0, 0], offset: 0.7, angular_velocity: 0.3,
     width: 1.0, lifetime: 10.0}
  - {type: twisting_plane, name: left_grip, normal: [-1, 0, 0], offset: 0.7, angular_velocity: 0.3,
     width: 1.0, lifetime: 10.0}
