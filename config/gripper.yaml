# csm_node parameters for the bundled scene "gripper" (775 particles): a scripted two-finger
# gripper (csm_gripper, launch/gripper.launch.py) squeezes a soft ball, then grasps and tears a
# bar. The fingers are declared in the scene; `colliders` adds more kinematic colliders from a
# params file (a YAML list in the scene's collider fields, docs/NODE.md "Colliders"): here a
# static post the script never reaches, whose wrench stays zero.
#   csm_node --ros-args --params-file config/gripper.yaml
/**/csm_node:
  ros__parameters:
    scene: gripper
    colliders: "[{name: post, shape: cylinder, dimensions: [0.4, 0.03], position: [-0.9, 0.2, 0.0], orientation: [0.7071068, 0.0, 0.0, 0.7071068]}]"
    solver:
      device: auto                # CUDA when present, else cpu
      realtime_factor: 1.0
    output:
      frame_id: world
      publish_every: 1
      publish_clock: true
