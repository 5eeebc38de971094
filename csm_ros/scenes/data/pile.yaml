# A pile: four bodies, each with its own material, fall onto each other and onto the ground
# (y = 0) under gravity: a stiff elastic slab at the bottom, side by side on it a soft elastic
# ball and a plastic hollow ball (which keeps the dents of its landing), and a stiff cube with a
# low toughness (0.02) dropped into the saddle between the two balls. Each body is clustered on
# its own; particle collisions between bodies keep them apart (3 substeps; with 2 the cube's
# landing breaks it). The pile comes to rest within about 2 s: the cube lands whole and stays
# in the saddle, cradled by the soft ball, and no body sinks into the one it rests on (the
# plastic shell creeps outwards under the cube's wedge by a few mm/s). In the spirit of the
# reference bunniesCrash.json (several bodies colliding); the bodies here are procedural shapes.
name: pile
description: four bodies with different materials falling onto each other and the ground
params:
  solver.dt: 0.016666666666666666
  solver.substeps: 3
  material.rate_step: 0.005555555555555556   # materials defined per substep (1/180 s)
  solver.constraint_iterations: 4
  solver.relaxation: 0.5
  solver.gravity: [0.0, -9.81, 0.0]
  material.stiffness: 1.0
  material.damping: 0.3
  material.max_stretch: 0.1
  fracture.enabled: true
  contact.friction: 0.6
  contact.restitution: 0.0
bodies:
  - name: slab                     # stiff elastic
    shape: {type: box, size: [1.2, 0.3, 0.8]}
    spacing: 0.04
    seed: 0
    center: [0.0, 0.25, 0.0]
    mass: 0.1
    clustering: {n_clusters: 24, neighbor_radius: 0.2, kernel: invsq, algorithm: fuzzy, seed: 0}
    material: {material.stiffness: 1.0, material.damping: 0.2}
  - name: soft_ball                # soft elastic
    shape: {type: sphere, radius: 0.25}
    spacing: 0.04
    seed: 1
    center: [-0.27, 0.68, 0.0]
    mass: 0.1
    clustering: {n_clusters: 12, neighbor_radius: 0.15, kernel: invsq, algorithm: fuzzy, seed: 0}
    material: {material.stiffness: 0.15, material.damping: 0.2, material.max_stretch: 0.3}
  - name: plastic_shell            # plastic: keeps its dents
    shape: {type: shell, inner: 0.18, outer: 0.28}
    spacing: 0.04
    seed: 2
    center: [0.3, 0.71, 0.0]
    mass: 0.1
    clustering: {n_clusters: 16, neighbor_radius: 0.15, kernel: invsq, algorithm: fuzzy, seed: 0}
    material: {material.stiffness: 0.6, material.yield: 0.02, material.flow_rate: 1.0,
               material.hardening: 0.05}
  - name: brittle_cube             # stiff and brittle
    shape: {type: box, size: [0.35, 0.35, 0.35]}
    spacing: 0.04
    seed: 3
    center: [0.02, 1.25, 0.0]
    mass: 0.1
    clustering: {n_clusters: 8, neighbor_radius: 0.15, kernel: invsq, algorithm: fuzzy, seed: 0}
    material: {material.stiffness: 1.0, fracture.toughness: 0.02}
planes:
  - {name: ground, normal: [0, 1, 0], offset: 0.0}
