"""launch/ and rviz/: the files compile, their arguments match the node's parameters, setup.py
installs them; where `launch`/`launch_ros` are importable (a full ROS install) csm.launch.py is
really parsed and started. The pip path has no launch wheels, so that part skips there."""

from __future__ import annotations

import ast
import importlib.util
import os
import runpy
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from csm_ros.ros.pointcloud import POINT_DTYPE
from csm_ros.spec.params import SPEC_BY_NAME
from ros_testing import REPO

LAUNCH_FILES = ["csm.launch.py", "two_nodes.launch.py", "gripper.launch.py"]
HAVE_LAUNCH = all(importlib.util.find_spec(m) is not None for m in ("launch", "launch_ros"))


def module_literals(path: Path) -> dict:
    """The module-level constants (literal assignments) of a Python file, read with ast."""
    out = {}
    for node in ast.parse(path.read_text(), filename=str(path)).body:
        if isinstance(node, ast.Assign) and len(node.targets) == 1 and isinstance(node.targets[0], ast.Name):
            try:
                out[node.targets[0].id] = ast.literal_eval(node.value)
            except ValueError:
                pass
    return out


@pytest.mark.parametrize("name", LAUNCH_FILES)
def test_launch_file_compiles_and_has_a_description(name):
    path = REPO / "launch" / name
    tree = ast.parse(path.read_text(), filename=str(path))
    compile(tree, str(path), "exec")
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)


def test_launch_arguments_match_the_node_parameters():
    c = module_literals(REPO / "launch" / "csm.launch.py")
    args, params = c["ARGUMENTS"], c["NODE_PARAMETERS"]
    assert {"scene", "device", "params_file", "namespace", "use_sim_time", "rviz"} <= set(args)
    assert set(params) <= set(args)
    for arg, param in params.items():
        assert param == "use_sim_time" or param in SPEC_BY_NAME, (arg, param)
        default = args[arg][0]
        if param in SPEC_BY_NAME and SPEC_BY_NAME[param].kind == "bool":
            assert default == str(SPEC_BY_NAME[param].default).lower(), arg
            assert arg in c["BOOLEAN"]
    assert args["use_sim_time"][0] == "false" and args["rviz"][0] == "false"
    two = module_literals(REPO / "launch" / "two_nodes.launch.py")["SIMULATIONS"]
    assert len(two) == 2 and all(set(a) <= set(args) for a in two.values())
    assert sum(a.get("publish_clock", "true") == "true" for a in two.values()) == 1  # one /clock per domain
    from csm_ros.scenes import list_scenes
    assert all(a["scene"] in list_scenes() for a in two.values())
    gripper = module_literals(REPO / "launch" / "gripper.launch.py")
    assert gripper["SIMULATION"]["scene"] in list_scenes()
    assert set(gripper["ARGUMENTS"]) <= set(args)  # handed on to csm.launch.py


def test_rviz_config():
    doc = yaml.safe_load((REPO / "rviz" / "csm.rviz").read_text())
    vm = doc["Visualization Manager"]
    assert vm["Global Options"]["Fixed Frame"] == SPEC_BY_NAME["output.frame_id"].default
    (cloud,) = [d for d in vm["Displays"] if d["Class"] == "rviz_default_plugins/PointCloud2"
                and d["Topic"]["Value"] == "points"]
    assert cloud["Color Transformer"] == "Intensity" and cloud["Channel Name"] == "fragment"
    assert "fragment" in POINT_DTYPE.names
    assert cloud["Topic"]["Reliability Policy"] == "Reliable" and cloud["Topic"]["Depth"] == 2
    topics = {d["Topic"]["Value"] for d in vm["Displays"] if "Topic" in d}
    assert {"points", "fracture_events", "fracture_markers"} <= topics
    assert not any(t.startswith("/") for t in topics)  # relative: works in the node's namespace


def test_setup_installs_launch_and_rviz(monkeypatch):
    import setuptools
    seen = {}
    monkeypatch.setattr(setuptools, "setup", lambda **kw: seen.update(kw))
    monkeypatch.chdir(REPO)
    runpy.run_path(str(REPO / "setup.py"), run_name="__main__")
    files = dict(seen["data_files"])
    assert sorted(files["share/csm_ros/launch"]) == sorted(f"launch/{n}" for n in LAUNCH_FILES)
    assert files["share/csm_ros/rviz"] == ["rviz/csm.rviz"]


#: runs a launch file with arguments (what `ros2 launch FILE a:=b` does), for the test below
LAUNCH_RUNNER = """
import sys
from launch import LaunchDescription, LaunchService
from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
path, *args = sys.argv[1:]
include = IncludeLaunchDescription(PythonLaunchDescriptionSource(path),
                                   launch_arguments=[tuple(a.split(":=", 1)) for a in args])
service = LaunchService()
service.include_launch_description(LaunchDescription([include]))
sys.exit(service.run())
"""


@pytest.mark.skipif(not HAVE_LAUNCH, reason="launch/launch_ros are not importable (no wheels on the pip path; "
                                             "a full ROS 2 install has them)")
@pytest.mark.parametrize("name,args,expect", [
    ("csm.launch.py", ["scene:=bar", "device:=cpu"], ["[csm_node]: scene 'bar'"]),
    ("two_nodes.launch.py", ["device:=cpu"], ["[lab_a.csm_node]: scene 'bar'",
                                              "[lab_b.csm_node]: scene 'fracturing_ball'"]),
    ("gripper.launch.py", ["device:=cpu"], ["[csm_node]: scene 'gripper'", "[csm_gripper]: gripper script"]),
])
def test_launch_starts_the_nodes(tmp_path, name, args, expect):
    """The launch file parsed by `launch` (its arguments), then run: the nodes come up on the
    scenes, namespaces and device given, and stop on SIGINT. Needs csm_ros installed (colcon
    build: the ament index, share/csm_ros/launch and lib/csm_ros/csm_node)."""
    from launch import LaunchContext
    from launch.launch_description_sources import PythonLaunchDescriptionSource
    path = str(REPO / "launch" / name)
    description = PythonLaunchDescriptionSource(path).get_launch_description(LaunchContext())
    declared = {a.name for a in description.get_launch_arguments()}
    assert {a.split(":=")[0] for a in args} <= declared
    proc = subprocess.Popen([sys.executable, "-c", LAUNCH_RUNNER, path, *args],
                            cwd=tmp_path, env=dict(os.environ, PYTHONUNBUFFERED="1"), stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, start_new_session=True)
    out = []
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline and not all(any(e in line for line in out) for e in expect):
            line = proc.stdout.readline()
            if not line:
                break
            out.append(line)
        missing = [e for e in expect if not any(e in line and ("on cpu" in line or "csm_node" not in e)
                                                for line in out)]
        assert not missing, "".join(out)
    finally:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10)


@pytest.mark.skipif(not HAVE_LAUNCH, reason="launch/launch_ros are not importable (no wheels on the pip path; "
                                             "a full ROS 2 install has them)")
def test_rviz_argument_adds_rviz_with_the_config(monkeypatch):
    """rviz:=true adds rviz2 with share/csm_ros/rviz/csm.rviz next to the node (built, not run:
    rviz2 is not a dependency, so its presence check is made to pass here; that check itself is
    the next test's)."""
    import csm_ros.ros.launch_checks as launch_checks
    asked = []
    monkeypatch.setattr(launch_checks, "require_packages", lambda names, why: asked.append((list(names), why)))
    from launch import LaunchContext
    from launch.launch_description_sources import PythonLaunchDescriptionSource
    source = PythonLaunchDescriptionSource(str(REPO / "launch" / "csm.launch.py"))
    description = source.get_launch_description(LaunchContext())
    context = LaunchContext()
    for a in description.get_launch_arguments():
        context.launch_configurations[a.name] = a.default_value[0].perform(context) if a.default_value else ""
    context.launch_configurations.update({"rviz": "true", "namespace": "lab", "scene": "bar", "publish_clock": "false"})
    (opaque,) = [e for e in description.entities if type(e).__name__ == "OpaqueFunction"]
    node, rviz = opaque.execute(context)
    assert asked == [(["rviz2"], "rviz:=true")]
    assert node.node_package == "csm_ros" and node.node_executable == "csm_node"
    assert rviz.node_package == "rviz2"
    args = [s.text for part in rviz.cmd for s in part if hasattr(s, "text")]  # the plain-text arguments
    assert any(a.endswith("share/csm_ros/rviz/csm.rviz") for a in args), args


def test_rviz_is_checked_before_anything_starts():
    """`rviz:=true` without rviz2 must fail before csm_node starts (it used to be left running):
    the launch file asks `launch_checks.require_packages` first, and that names what is missing."""
    from csm_ros.ros.launch_checks import missing_packages, require_packages
    with pytest.raises(RuntimeError, match="rviz:=true needs the ROS package.*no_such_package_csm"):
        require_packages(["no_such_package_csm"], "rviz:=true")
    assert missing_packages(["no_such_package_csm"]) == ["no_such_package_csm"]
    tree = ast.parse((REPO / "launch" / "csm.launch.py").read_text())
    actions = next(n for n in ast.walk(tree) if isinstance(n, ast.FunctionDef) and n.name == "_actions")
    lines = {"check": None, "node": None}
    for node in ast.walk(actions):
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "require_packages":
            lines["check"] = node.lineno
        if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "Node" and lines["node"] is None:
            lines["node"] = node.lineno
    assert lines["check"] is not None and lines["node"] is not None and lines["check"] < lines["node"]
