# csm_node parameters for the bundled scene "broken_heart" (20132 particles, 100 clusters):
# a plastic heart pulled apart by two moving grips until it tears.
#   csm_node --ros-args --params-file config/broken_heart.yaml
#   ros2 run csm_ros csm_node --ros-args --params-file $(ros2 pkg prefix csm_ros)/share/csm_ros/config/broken_heart.yaml
# "/**/csm_node" matches the node in any namespace (-r __ns:=/lab). Material, fracture and
# solver.dt come from the scene file; set them here to override (floats need a decimal point).
/**/csm_node:
  ros__parameters:
    scene: broken_heart
    solver:
      device: auto                # CUDA when present, else cpu
      realtime_factor: 1.0        # 0: as fast as possible
    projectile:
      radius: 0.08                # [m]
      momentum_scale: 0.5
    impulse:
      radius: 0.15                # [m]
    output:
      frame_id: world
      publish_every: 1
      publish_clock: true
