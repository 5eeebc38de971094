# A scripted two-finger gripper (csm_gripper, launch/gripper.launch.py) meets two bodies on the
# ground: it squeezes a soft ball (left), lets go, then grasps the free end of a brittle bar
# whose other end is held (x > 0.7 m) and pulls until the bar tears. The fingers are kinematic
# box colliders whose poses come on finger_left/pose and finger_right/pose; their wrenches go
# out on finger_left/wrench and finger_right/wrench every step.
name: gripper
description: a scripted two-finger gripper squeezes a soft ball, then grasps and tears a bar
params:
  solver.dt: 0.016666666666666666
  solver.substeps: 2
  material.rate_step: 0.008333333333333333
  solver.constraint_iterations: 4
  solver.gravity: [0.0, -9.81, 0.0]
  material.stiffness: 0.5
  material.damping: 0.3
  material.max_stretch: 0.1
  fracture.enabled: true
  fracture.toughness: .inf
bodies:
  - name: ball
    shape: {type: sphere, radius: 0.1}
    spacing: 0.025
    center: [-0.5, 0.1, 0.0]
    mass: 0.002
    clustering: {n_clusters: 12, neighbor_radius: 0.08, seed: 0}
    material: {material.stiffness: 0.1}
  - name: bar
    shape: {type: bar, size: [0.8, 0.1, 0.1]}
    spacing: 0.025
    center: [0.4, 0.05, 0.0]
    mass: 0.002
    clustering: {n_clusters: 24, neighbor_radius: 0.08, seed: 0}
    material: {fracture.toughness: 0.06}
planes:
  - {name: ground, normal: [0, 1, 0], offset: 0.0}
interactions:
  - {type: constraint_plane, name: bar_anchor, normal: [1, 0, 0], offset: 0.7}
  - {type: collider, name: finger_left, shape: box, dimensions: [0.06, 0.06, 0.04], position: [-0.5, 0.1, 0.25]}
  - {type: collider, name: finger_right, shape: box, dimensions: [0.06, 0.06, 0.04], position: [-0.5, 0.1, -0.25]}
