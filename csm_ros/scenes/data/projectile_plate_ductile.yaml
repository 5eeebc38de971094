# Ductile plate shot through: the same held 1 x 0.667 x 0.067 m plate and projectile as
# projectile_plate_brittle, but the material flows plastically (yield 0.013, flow rate 100,
# hardening 0.02) with toughness 0.05 (boost 3, falloff 0.05/s), so the plate dents and tears
# a plug out around the projectile, in fewer fragments than the brittle one (toughness 0.045-0.06
# all tear it here: 0.05 sits inside that range, not on its edge). Mirrors the
# reference projectilePlateDuctileStrong.json (20335 particles, 63 clusters r = 0.1125 m,
# damping 0.6, no gravity; its toughness 0.025 shatters this plate into hundreds of pieces);
# the plate here is sampled procedurally.
name: projectile_plate_ductile
description: plastic plate held at two edges, dented and torn by a projectile (ductile fracture)
params:
  solver.dt: 0.016666666666666666
  solver.constraint_iterations: 4
  solver.relaxation: 0.3
  solver.gravity: [0.0, 0.0, 0.0]
  material.stiffness: 1.0
  material.damping: 0.6
  material.max_stretch: 0.2
  material.yield: 0.013
  material.flow_rate: 100.0
  material.hardening: 0.02
  fracture.enabled: true
  fracture.toughness: 0.05
  fracture.toughness_boost: 3.0
  fracture.toughness_falloff: 0.05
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
