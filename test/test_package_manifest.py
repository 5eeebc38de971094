"""package.xml names only rosdep keys that exist, and every runtime dependency is installed by
one of the README's two routes on a ROS install (rosdep, or its pip line)."""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: requirements.txt name -> the rosdep key that installs it on a ROS install (None: pip)
ROSDEP_OF = {"numpy": "python3-numpy", "pyyaml": "python3-yaml", "matplotlib": "python3-matplotlib",
             "trimesh": "python3-trimesh-pip", "rosbags": "python3-rosbags-pip", "warp-lang": None, "viser": None,
             "pytest": "python3-pytest", "hypothesis": "python3-hypothesis"}


def vendored_keys() -> set[str]:
    lines = (ROOT / "test" / "data" / "rosdep_keys_jazzy.txt").read_text(encoding="utf-8").splitlines()
    return {line.strip() for line in lines if line.strip() and not line.startswith("#")}


def manifest_depends() -> dict[str, set[str]]:
    root = ET.parse(ROOT / "package.xml").getroot()
    out: dict[str, set[str]] = {}
    for el in root:
        if el.tag.endswith("depend"):
            out.setdefault(el.tag, set()).add(el.text.strip())
    return out


def requirements() -> dict[str, str]:
    out = {}
    for line in (ROOT / "requirements.txt").read_text(encoding="utf-8").splitlines():
        line = line.split("#")[0].strip()
        if line:
            name, _, version = line.partition("==")
            out[name.strip().lower()] = version.strip()
    return out


def test_every_dependency_key_exists_in_rosdistro():
    keys = vendored_keys()
    assert len(keys) > 3000  # the lists, not a stub
    missing = {k for names in manifest_depends().values() for k in names if k not in keys}
    assert not missing, f"not rosdep keys (ros/rosdistro rosdep/*.yaml, jazzy/distribution.yaml): {missing}"


def test_every_requirement_is_installed_by_rosdep_or_the_readme_pip_line():
    depends = set().union(*manifest_depends().values())
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    pip_lines = [line for line in readme.splitlines() if "pip install" in line and "venv" in line]
    assert pip_lines, "the README's ROS install recipe has no pip line"
    for name, version in requirements().items():
        assert name in ROSDEP_OF, f"{name}: say how a ROS install gets it (ROSDEP_OF)"
        key = ROSDEP_OF[name]
        if key is not None:
            assert key in depends, f"{name}: package.xml lacks {key}"
        if key is None or key.endswith("-pip"):  # pip keys: rosdep's system pip is refused (PEP 668)
            assert any(re.search(rf"\b{re.escape(name)}=={re.escape(version)}\b", line) for line in pip_lines), \
                f"{name}=={version} is not on the README's pip line"


def test_the_readme_rosdep_line_skips_the_pip_keys():
    """rosdep installs a ``-pip`` key with the system's pip, which Ubuntu 24.04 refuses (PEP 668,
    externally managed): the README's rosdep line skips each one (the pip line installs it)."""
    readme = (ROOT / "README.md").read_text(encoding="utf-8")
    lines = [line for line in readme.splitlines() if "rosdep install --from-paths" in line]
    assert len(lines) == 1, lines
    skipped = set(re.search(r'--skip-keys "([^"]*)"', lines[0]).group(1).split())
    pip_keys = {k for k in manifest_depends().get("exec_depend", set()) if k.endswith("-pip")}
    assert pip_keys, "package.xml has no pip key (then this test has nothing to check)"
    assert pip_keys <= skipped, f"rosdep would pip-install system-wide: {sorted(pip_keys - skipped)}"


#: imported module -> its rosdep key, where the two names differ
KEY_OF_MODULE = {"yaml": "python3-yaml", "numpy": "python3-numpy", "matplotlib": "python3-matplotlib",
                 "trimesh": "python3-trimesh-pip", "rosbags": "python3-rosbags-pip"}


def imported_modules(paths) -> set[str]:
    """Top-level names of the modules the files import (``import a.b`` and ``from a.b import c``: ``a``)."""
    import ast
    names = set()
    for path in paths:
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"))):
            if isinstance(node, ast.Import):
                names |= {alias.name.split(".")[0] for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                names.add(node.module.split(".")[0])
    return names


def test_every_imported_ros_package_is_an_exec_depend():
    """Each ROS package (or rosdep-keyed library) the installed code and launch files import is an
    exec_depend of package.xml, not only reached through another package's dependencies."""
    import sys
    files = sorted((ROOT / "csm_ros").rglob("*.py")) + sorted((ROOT / "launch").glob("*.launch.py"))
    modules = imported_modules(files) - set(sys.stdlib_module_names) - {"csm_ros"}
    assert {"rclpy", "launch_ros", "numpy"} <= modules  # the scan sees imports, not a stub
    keys = vendored_keys()
    needed = {KEY_OF_MODULE.get(m, m) for m in modules} & keys
    declared = manifest_depends().get("exec_depend", set())
    assert not needed - declared, f"imported but not exec_depend in package.xml: {sorted(needed - declared)}"
