# Fire a projectile (radius projectile.radius) from x = -2 m along +x at 10 m/s.
#   ros2 topic pub --once projectile nav_msgs/msg/Odometry "$(cat msg_examples/projectile.yaml)"
header:
  frame_id: world
pose:
  pose:
    position: {x: -2.0, y: 0.0, z: 0.0}
twist:
  twist:
    linear: {x: 10.0, y: 0.0, z: 0.0}
