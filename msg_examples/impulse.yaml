# Kick every particle within impulse.radius of the origin upwards by 3 m/s.
#   ros2 topic pub --once impulse nav_msgs/msg/Odometry "$(cat msg_examples/impulse.yaml)"
# pose.covariance[0], if non-zero, overrides the radius [m] for this command.
header:
  frame_id: world
pose:
  pose:
    position: {x: 0.0, y: 0.0, z: 0.0}
twist:
  twist:
    linear: {x: 0.0, y: 3.0, z: 0.0}
    angular: {x: 0.0, y: 0.0, z: 0.0}
