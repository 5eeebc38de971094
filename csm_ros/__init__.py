"""csm_ros: clustered shape matching with plasticity and fracture on NVIDIA Warp, as a ROS 2 node."""

__version__ = "0.1.0"
