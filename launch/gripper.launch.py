"""The scripted two-finger gripper demo: `csm_node` on the bundled `gripper` scene and the
`csm_gripper` node that publishes the finger poses (csm_ros/demo/gripper.py).

    ros2 launch csm_ros gripper.launch.py device:=cpu rviz:=true

The fingers squeeze the soft ball, let go, then grasp the bar's free end and pull until it
tears; the wrenches come on finger_left/wrench and finger_right/wrench.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
from launch.substitutions import LaunchConfiguration, PathJoinSubstitution
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

#: arguments of csm.launch.py this demo fixes
SIMULATION = {"scene": "gripper"}
#: launch argument -> (default, description), handed on to csm.launch.py
ARGUMENTS = {
    "device": ("", "solver.device of the simulation; empty: auto"),
    "rviz": ("false", "true | false: start RViz2 with share/csm_ros/rviz/csm.rviz"),
    "namespace": ("", "namespace of both nodes"),
}


def generate_launch_description():
    csm = PathJoinSubstitution([FindPackageShare("csm_ros"), "launch", "csm.launch.py"])
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text)
         for name, (default, text) in ARGUMENTS.items()]
        + [IncludeLaunchDescription(PythonLaunchDescriptionSource(csm),
                                    launch_arguments={**{k: LaunchConfiguration(k) for k in ARGUMENTS},
                                                      **SIMULATION}.items()),
           Node(package="csm_ros", executable="csm_gripper", namespace=LaunchConfiguration("namespace"),
                output="screen")])
