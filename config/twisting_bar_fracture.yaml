# csm_node parameters for the bundled scene "twisting_bar_fracture" (5317 particles): the plastic 2 m bar twisted by two
# counter-rotating grips until it tears into fragments; no gravity.
#   csm_node --ros-args --params-file config/twisting_bar_fracture.yaml
#   ros2 run csm_ros csm_node --ros-args --params-file $(ros2 pkg prefix csm_ros)/share/csm_ros/config/twisting_bar_fracture.yaml
# "/**/csm_node" matches the node in any namespace (-r __ns:=/lab). Material, fracture and
# solver.dt come from the scene file; set them here to override (floats need a decimal point).
/**/csm_node:
  ros__parameters:
    scene: twisting_bar_fracture
    solver:
      device: auto                # CUDA when present, else cpu
      realtime_factor: 1.0        # 0: as fast as possible
    projectile:
      radius: 0.15                # [m]
      momentum_scale: 0.5
    impulse:
      radius: 0.3                 # [m]
    output:
      frame_id: world
      publish_every: 1
      publish_clock: true
