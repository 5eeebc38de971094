# Add (or replace) the named interaction "twist": a twisting grip holding the particles beyond
# x = 0.2 m and turning them at 0.5 rad/s about +x for 4 s. Any scene interaction type works
# (moving_plane, twisting_plane, tilting_plane, constraint_plane, barrier_plane, cylinder,
# projectile) with the fields of the scene format; {name: twist, remove: true} removes it.
#   ros2 topic pub --once interaction std_msgs/msg/String "$(cat msg_examples/interaction.yaml)"
data: "{type: twisting_plane, name: twist, normal: [1.0, 0.0, 0.0], offset: 0.2, angular_velocity: 0.5, lifetime: 4.0}"
