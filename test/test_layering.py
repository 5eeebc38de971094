"""The package's layering, read from the import statements of its source files.

- `csm_ros.spec` (the shared vocabulary) imports neither the solver, the scene loaders nor Warp;
- `csm_ros.solver` imports no ROS and not `csm_ros.scenes` (it takes specs, never files);
- `csm_ros.scenes` imports no ROS and not the solver (only the vocabulary);
- `csm_ros.runner` (the node's simulation thread) imports no ROS;
- nothing outside `csm_ros.ros`, `csm_ros.demo`, `csm_ros.view` and the benchmarks imports ROS.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "csm_ros"
ROS_ROOTS = {"rclpy", "rosidl_runtime_py", "sensor_msgs", "std_msgs", "geometry_msgs", "visualization_msgs",
             "diagnostic_msgs", "rosgraph_msgs", "builtin_interfaces", "shape_msgs", "tf2_ros", "launch",
             "launch_ros", "rosbags"}


def _imports(path: Path) -> set[str]:
    """Absolute names of every module `path` imports (relative imports resolved)."""
    module = ".".join(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    package = module.rsplit(".", 1)[0] if path.name != "__init__.py" else module.rsplit(".", 1)[0]
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                names.add(".".join(base + ([node.module] if node.module else [])))
            else:
                names.add(node.module)
    return names


def _files(sub: str) -> list[Path]:
    return sorted((PACKAGE / sub).rglob("*.py"))


@pytest.mark.parametrize("sub, forbidden", [
    ("spec", ("csm_ros.solver", "csm_ros.scenes", "csm_ros.ros", "warp")),
    ("solver", ("csm_ros.scenes", "csm_ros.ros")),
    ("scenes", ("csm_ros.solver", "csm_ros.ros")),
    ("runner", ("csm_ros.ros",)),
])
def test_layer_imports(sub, forbidden):
    bad = []
    for path in _files(sub):
        for name in _imports(path):
            root = name.split(".")[0]
            if root in ROS_ROOTS or any(name == f or name.startswith(f + ".") for f in forbidden):
                bad.append(f"{path.relative_to(PACKAGE)} imports {name}")
    assert not bad, "\n".join(bad)


def test_the_checker_sees_imports():
    """The scan itself finds what it must forbid (the ROS layer does import rclpy and the solver)."""
    names = set().union(*(_imports(p) for p in _files("ros")))
    assert "rclpy" in {n.split(".")[0] for n in names}
    assert any(n.startswith("csm_ros.solver") for n in names)
