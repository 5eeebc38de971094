# Default scene: a heart pulled apart along +-x by two moving planes until it tears into two
# halves through the middle (by about 3-4.5 s), as the reference brokenHeart.json does (Jones et
# al. I3D 2016; same parameters, 20132 particles, 100 clusters) but for 1 strain-limiting
# iteration instead of 4 (the cheapest setting on the Pareto front of benchmarks/ACCURACY.md:
# the same error as 2-8; halves for clustering seeds 0-2 with 1, 2 and 4). The heart is generated procedurally: a 2D
# heart outline with the reference's top notch, 0.24 m deep, its rim rounded (shapes.heart), so
# it has the reference's distribution of material along x: level over the middle 0.5 m, not
# peaked at x = 0 (a heart thickest in the middle tears a small piece off at a grip instead).
name: broken_heart
description: plastic heart pulled apart by two grips; ductile fracture, no gravity
params:
  solver.dt: 0.016666666666666666
  solver.constraint_iterations: 1
  solver.relaxation: 0.3
  solver.gravity: [0.0, 0.0, 0.0]
  material.stiffness: 0.8
  material.damping: 0.5
  material.max_stretch: 0.5
  material.yield: 0.0
  material.flow_rate: 10.0
  material.hardening: 0.05
  fracture.enabled: true
  fracture.toughness: 0.12
bodies:
  - name: heart
    shape: {type: heart, size: [1.0, 0.9, 0.24]}
    count: 20132
    seed: 0
    mass: 0.1
    clustering: {n_clusters: 100, neighbor_radius: 0.09, kernel: invsq, algorithm: fuzzy, seed: 0}
interactions:
  - {type: moving_plane, name: right_grip, normal: [1, 0, 0], offset: 0.4, velocity: 0.1}
  - {type: moving_plane, name: left_grip, normal: [-1, 0, 0], offset: 0.4, velocity: 0.1}
