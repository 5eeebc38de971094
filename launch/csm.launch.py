"""Launch `csm_node`, optionally with RViz2.

    ros2 launch csm_ros csm.launch.py scene:=bar device:=cpu rviz:=true
    ros2 launch csm_ros csm.launch.py params_file:=$(ros2 pkg prefix csm_ros)/share/csm_ros/config/bar.yaml
    ros2 launch csm_ros csm.launch.py namespace:=lab publish_clock:=false

An empty `scene` or `device` leaves the parameter to the params file (or the node's default);
a non-empty one overrides the params file. RViz starts in the node's namespace with
share/csm_ros/rviz/csm.rviz (relative topic names, so it finds the namespaced topics).
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
from launch_ros.substitutions import FindPackageShare

#: launch argument -> (default, description)
ARGUMENTS = {
    "scene": ("", "bundled scene name or scene file (parameter scene); empty: the params file's or broken_heart"),
    "device": ("", "auto | cpu | cuda | cuda:N (parameter solver.device); empty: the params file's or auto"),
    "params_file": ("", "node params file (e.g. share/csm_ros/config/bar.yaml); empty: none"),
    "namespace": ("", "namespace of the node (and of RViz)"),
    "use_sim_time": ("false", "true | false: the node (and RViz) on /clock time"),
    "publish_clock": ("true", "true | false (parameter output.publish_clock); false for all but one simulation"),
    "rviz": ("false", "true | false: start RViz2 with share/csm_ros/rviz/csm.rviz"),
    "status_interval": ("10.0", "seconds between the node's INFO status lines (parameter output.status_interval); "
                                "0: none"),
}

#: launch argument -> node parameter it sets (the test checks these against the node's parameters)
NODE_PARAMETERS = {
    "scene": "scene",
    "device": "solver.device",
    "use_sim_time": "use_sim_time",
    "publish_clock": "output.publish_clock",
    "status_interval": "output.status_interval",
}

BOOLEAN = ("use_sim_time", "publish_clock", "rviz")


def _actions(context):
    value = {name: LaunchConfiguration(name).perform(context).strip() for name in ARGUMENTS}
    for name in BOOLEAN:
        if value[name].lower() not in ("true", "false"):
            raise ValueError(f"launch argument {name}:={value[name]} is not true or false")
    if value["rviz"].lower() == "true":  # before any node starts: none is left running if this fails
        from csm_ros.ros.launch_checks import require_packages
        require_packages(["rviz2"], "rviz:=true")
    parameters = [value["params_file"]] if value["params_file"] else []
    overrides = {NODE_PARAMETERS[name]: value[name] for name in ("scene", "device") if value[name]}
    overrides.update({NODE_PARAMETERS[name]: value[name].lower() == "true" for name in ("use_sim_time", "publish_clock")})
    try:
        overrides[NODE_PARAMETERS["status_interval"]] = float(value["status_interval"])
    except ValueError:
        raise ValueError(f"launch argument status_interval:={value['status_interval']} is not a number") from None
    parameters.append(overrides)
    actions = [Node(package="csm_ros", executable="csm_node", name="csm_node", namespace=value["namespace"],
                    parameters=parameters, output="screen", emulate_tty=True)]
    if value["rviz"].lower() == "true":
        config = FindPackageShare("csm_ros").perform(context) + "/rviz/csm.rviz"
        actions.append(Node(package="rviz2", executable="rviz2", name="rviz2", namespace=value["namespace"],
                            arguments=["-d", config],
                            parameters=[{"use_sim_time": overrides["use_sim_time"]}], output="screen"))
    return actions


def generate_launch_description():
    return LaunchDescription(
        [DeclareLaunchArgument(name, default_value=default, description=text)
         for name, (default, text) in ARGUMENTS.items()] + [OpaqueFunction(function=_actions)])
