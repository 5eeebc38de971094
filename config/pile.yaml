# csm_node parameters for the bundled scene "pile" (four bodies, about 7200 particles): a stiff slab, a
# soft ball, a plastic shell and a brittle cube falling onto each other and the ground.
#   csm_node --ros-args --params-file config/pile.yaml
#   ros2 run csm_ros csm_node --ros-args --params-file $(ros2 pkg prefix csm_ros)/share/csm_ros/config/pile.yaml
# "/**/csm_node" matches the node in any namespace (-r __ns:=/lab). Material, fracture and
# solver.dt come from the scene file; set them here to override (floats need a decimal point).
/**/csm_node:
  ros__parameters:
    scene: pile
    solver:
      device: auto                # CUDA when present, else cpu
      realtime_factor: 1.0        # 0: as fast as possible
    projectile:
      radius: 0.1                 # [m]
      momentum_scale: 0.5
    impulse:
      radius: 0.2                 # [m]
    output:
      frame_id: world
      publish_every: 1
      publish_clock: true
