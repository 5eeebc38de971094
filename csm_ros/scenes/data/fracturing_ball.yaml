# A hollow ball dropped on the ground: a spherical shell (outer radius 0.5 m, inner 0.4 m,
# 5098 particles) starts at y = 0.4 m, falls 1.9 m under gravity -10 m/s^2 onto the ground
# plane y = -2 m (about 6 m/s at impact) and breaks into brittle fragments (toughness 0.035,
# boost 1, falloff 0.5/s: a few large pieces and chips for every clustering seed tried, 0-2;
# at 0.045 it only chips, on the edge of that regime). Mirrors the reference fracturingBall.json (sphericalShell5k,
# 30 clusters r = 0.24 m, alpha 0.3, omega 0.2, 8 iterations, maxStretch 0.1, damping 0.18;
# its toughness 0.22 only squashes this shell); the shell here is sampled procedurally.
# 2 substeps and 2 strain-limiting iterations: the cheapest setting within 1 % of the diagonal
# of a converged run (0.80 %; 1 substep with 8 iterations, the reference's, is at 1.7 %), chosen
# from the Pareto front of benchmarks/ACCURACY.md; a few large pieces for seeds 0-2 with it too.
name: fracturing_ball
description: hollow ball dropped onto the ground, breaking on impact (brittle fracture)
params:
  solver.dt: 0.016666666666666666
  solver.substeps: 2
  solver.constraint_iterations: 2
  solver.relaxation: 0.2
  solver.gravity: [0.0, -10.0, 0.0]
  material.stiffness: 0.3
  material.damping: 0.18
  material.max_stretch: 0.1
  material.flow_rate: 0.0
  fracture.enabled: true
  fracture.toughness: 0.035
  fracture.toughness_boost: 1.0
  fracture.toughness_falloff: 0.5
bodies:
  - name: ball
    shape: {type: shell, inner: 0.4, outer: 0.5}
    count: 5098
    seed: 0
    center: [0.0, 0.4, 0.0]
    mass: 0.1
    clustering: {n_clusters: 30, neighbor_radius: 0.24, kernel: invsq, algorithm: fuzzy, seed: 0}
planes:
  - {name: ground, normal: [0, 1, 0], offset: -2.0}
