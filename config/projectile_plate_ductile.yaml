# csm_node parameters for the bundled scene "projectile_plate_ductile" (20335 particles): a plastic plate held at two
# edges, dented and torn by a projectile (ductile fracture); no gravity.
#   csm_node --ros-args --params-file config/projectile_plate_ductile.yaml
#   ros2 run csm_ros csm_node --ros-args --params-file $(ros2 pkg prefix csm_ros)/share/csm_ros/config/projectile_plate_ductile.yaml
# "/**/csm_node" matches the node in any namespace (-r __ns:=/lab). Material, fracture and
# solver.dt come from the scene file; set them here to override (floats need a decimal point).
/**/csm_node:
  ros__parameters:
    scene: projectile_plate_ductile
    solver:
      device: auto                # CUDA when present, else cpu
      realtime_factor: 1.0        # 0: as fast as possible
    projectile:
      radius: 0.1                 # [m]
      momentum_scale: 10.0
    impulse:
      radius: 0.1                 # [m]
    output:
      frame_id: world
      publish_every: 1
      publish_clock: true
