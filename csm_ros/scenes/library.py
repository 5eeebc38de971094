"""Bundled scenes: YAML files under ``csm_ros/scenes/data/`` (installed as package data).

Bundled bodies are generated procedurally at load time; no reference data is shipped.
"""

from __future__ import annotations

from pathlib import Path

from csm_ros.spec.errors import SceneError

DATA_DIR = Path(__file__).resolve().parent / "data"
#: The scene loaded when none is named.
DEFAULT_SCENE = "broken_heart"


def list_scenes() -> list[str]:
    """Names of the bundled scenes, sorted."""
    return sorted(p.stem for p in DATA_DIR.glob("*.yaml"))


def scene_path(name: str) -> Path:
    """Path of the bundled scene `name`; an unknown name raises `SceneError` listing the names."""
    path = DATA_DIR / f"{name}.yaml"
    if not isinstance(name, str) or "/" in name or "\\" in name or not path.is_file():
        raise SceneError("<bundled scenes>", "scene",
                         f"unknown scene {name!r}; available: {', '.join(list_scenes())}")
    return path
