# An elastic bar (2 m x 0.4 m x 0.4 m, like the reference twisting-bar body) dropped onto the
# ground under gravity.
name: bar
description: elastic bar falling onto a ground plane
params:
  solver.dt: 0.016666666666666666
  solver.constraint_iterations: 8
  solver.relaxation: 0.3
  solver.gravity: [0.0, -9.81, 0.0]
  material.stiffness: 1.0
  material.damping: 0.1
  material.max_stretch: 0.1
  material.flow_rate: 0.0
  fracture.enabled: false
bodies:
  - name: bar
    shape: {type: bar, size: [2.0, 0.4, 0.4]}
    count: 5317
    seed: 0
    center: [0.0, 0.0, 0.0]
    mass: 0.1
    clustering: {n_clusters: 40, neighbor_radius: 0.15, kernel: invsq, algorithm: fuzzy, seed: 0}
planes:
  - {name: ground, normal: [0, 1, 0], offset: -1.0}
