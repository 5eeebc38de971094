# Brittle plate shot through: a 1 x 0.667 x 0.067 m elastic plate held along its top
# (y > 0.28 m) and bottom (y < -0.31 m) edges by two fixed grips (moving planes with speed 0)
# is hit in the middle by a projectile (radius 0.1 m, from z = -0.15 m at 0.3 m/s along +z,
# momentum scale 10); no plasticity and a toughness of 0.05 (the reference's 0.07 gives only
# a few pieces here), so it shatters into several
# fragments. Mirrors the reference projectilePlateBrittleStrong.json (20335 particles,
# 63 clusters r = 0.1125 m, alpha 1, omega 0.3, 4 iterations, maxStretch 0.2, damping 0.5,
# delayRepeatedFracture off, no gravity); the plate here is sampled procedurally. 1 strain-
# limiting iteration (the reference's 4 give the same error against a converged run, 19 % slower;
# benchmarks/ACCURACY.md): a hole and a plug for seeds 0-2 with it too.
name: projectile_plate_brittle
description: elastic plate held at two edges, shattered by a projectile (brittle fracture)
params:
  solver.dt: 0.016666666666666666
  solver.constraint_iterations: 1
  solver.relaxation: 0.3
  solver.gravity: [0.0, 0.0, 0.0]
  material.stiffness: 1.0
  material.damping: 0.5
  material.max_stretch: 0.2
  material.flow_rate: 0.0
  fracture.enabled: true
  fracture.toughness: 0.05
  fracture.delay_repeated: false
bodies:
  - name: plate
    shape: {type: plate, size: [1.0, 0.6667], thickness: 0.0667}
    count: 20335
    seed: 0
    mass: 0.1
    clustering: {n_clusters: 63, neighbor_radius: 0.1125, kernel: invsq, algorithm: fuzzy, seed: 0}
interactions:
  - {type: moving_plane, name: top_grip, normal: [0, 1, 0], offset: 0.28, velocity: 0.0}
  - {type: moving_plane, name: bottom_grip, normal: [0, -1, 0], offset: 0.31, velocity: 0.0}
  - {type: projectile, name: projectile, start: [0.0, 0.0, -0.15], velocity: [0.0, 0.0, 0.3],
     radius: 0.1, momentum_scale: 10.0}
