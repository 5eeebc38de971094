"""Checks a launch file makes before it starts anything (no `launch` import here, so the pip
path can test them)."""

from __future__ import annotations


def missing_packages(names) -> list[str]:
    """The ROS packages of `names` that the ament index (``AMENT_PREFIX_PATH``) does not hold."""
    from ament_index_python.packages import PackageNotFoundError, get_package_prefix
    missing = []
    for name in names:
        try:
            get_package_prefix(name)
        except (PackageNotFoundError, LookupError, OSError):  # (OSError: no AMENT_PREFIX_PATH at all)
            missing.append(name)
    return missing


def require_packages(names, why: str) -> None:
    """Raise RuntimeError naming the missing packages of `names` (and `why` they are needed),
    so a launch fails before it starts any node instead of leaving the ones it started running."""
    missing = missing_packages(names)
    if missing:
        raise RuntimeError(f"{why} needs the ROS package(s) {', '.join(missing)}, which are not installed "
                           "(not in the ament index); install them or leave the option off")
