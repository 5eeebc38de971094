# Add (or move) the barrier plane "floor" through y = -1 m with normal +y (the orientation's
# z axis: -90 degrees about x), rising at 0.05 m/s.
#   ros2 topic pub --once plane nav_msgs/msg/Odometry "$(cat msg_examples/plane.yaml)"
# An orientation of all zeros removes the named plane.
header:
  frame_id: world
child_frame_id: floor
pose:
  pose:
    position: {x: 0.0, y: -1.0, z: 0.0}
    orientation: {x: -0.7071067811865476, y: 0.0, z: 0.0, w: 0.7071067811865476}
twist:
  twist:
    linear: {x: 0.0, y: 0.05, z: 0.0}
