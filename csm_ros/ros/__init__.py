"""ROS 2 layer of csm_ros: the `csm_node` node, message conversions, parameter plumbing.

The solver (`csm_ros.solver`) imports nothing from here; this package imports the solver.
"""
