"""Scene loading: bundled scenes, csm_ros YAML scene files and reference JSON scenes.

`load_scene` accepts a bundled scene name (`list_scenes`), a ``.yaml``/``.yml`` file
(`csm_ros.scenes.yaml_scene`) or a reference ``.json`` / ``convergenceTest_N.txt`` file
(`csm_ros.scenes.reference_json`), and returns a validated `SceneSpec`. Every input problem
raises `SceneError` naming the file and the key.
"""

from __future__ import annotations

import os
from pathlib import Path

from csm_ros.spec.errors import SceneError
from csm_ros.spec.scene import BodySpec, ClusteringSpec, ClusterSet, SceneSpec, StaticPlane
from .library import DEFAULT_SCENE, list_scenes, scene_path

__all__ = [
    "DEFAULT_SCENE", "BodySpec", "ClusterSet", "ClusteringSpec", "SceneError", "SceneSpec",
    "StaticPlane", "list_scenes", "load_scene", "scene_path",
]

_YAML_SUFFIXES = (".yaml", ".yml")
_REFERENCE_SUFFIXES = (".json", ".txt")


def load_scene(source: str | os.PathLike) -> SceneSpec:
    """Load a scene from a bundled name, a YAML scene file or a reference JSON scene file."""
    text = os.fspath(source)
    path = Path(text)
    suffix = path.suffix.lower()
    if not suffix and os.sep not in text and "/" not in text and not path.exists():
        return _load_yaml(scene_path(text))  # bundled name (unknown: SceneError with the list)
    if suffix in _YAML_SUFFIXES:
        return _load_yaml(path)
    if suffix in _REFERENCE_SUFFIXES:
        from .reference_json import load_reference_scene

        return load_reference_scene(path)
    raise SceneError(path, "(file)", f"unknown scene file type '{suffix or 'none'}': expected a bundled "
                     f"name ({', '.join(list_scenes())}), .yaml/.yml or reference .json/.txt")


def _load_yaml(path: Path) -> SceneSpec:
    from .yaml_scene import load_yaml_scene

    return load_yaml_scene(path)
