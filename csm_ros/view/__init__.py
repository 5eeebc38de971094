"""`csm_view`: a live 3D view of the node's stream in a web browser (viser), for machines
without RViz.

Modules: `decode` (messages -> NumPy arrays), `colors` (point colours), `shapes`
(visualization_msgs markers -> plain shape records), `scene` (the viser scene kept in step
with the stream), `viewer` (the rclpy node and the console entry point).
"""
