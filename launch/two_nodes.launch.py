"""Two simulations side by side in namespaces `lab_a` and `lab_b` (csm.launch.py twice).

    ros2 launch csm_ros two_nodes.launch.py device:=cpu

`lab_a` runs the bar and publishes /clock; `lab_b` runs the fracturing ball without /clock
(one clock per domain). Topics: /lab_a/points, /lab_b/points, ...; services
/lab_a/csm_node/reset, ...
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.substitutions import FindPackageShare

#: namespace -> arguments of csm.launch.py
SIMULATIONS = {
    "lab_a": {"scene": "bar", "publish_clock": "true"},
    "lab_b": {"scene": "fracturing_ball", "publish_clock": "false"},
}


def generate_launch_description():
    csm = PathJoinSubstitution([FindPackageShare("csm_ros"), "launch", "csm.launch.py"])
    return LaunchDescription(
        [DeclareLaunchArgument("device", default_value="", description="solver.device of both nodes")]
        + [IncludeLaunchDescription(PythonLaunchDescriptionSource(csm),
                                    launch_arguments={"namespace": ns, "device": LaunchConfiguration("device"),
                                                      **args}.items())
           for ns, args in SIMULATIONS.items()])
