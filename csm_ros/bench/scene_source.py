"""Scene names the benchmarks accept, and where the reference scene files live.

A scene is named by a bundled name (``broken_heart``), a YAML or reference JSON file path, or
``ref:NAME`` for ``NAME.json`` under the reference scenes folder (``ref:brokenHeart``,
``ref:CubeComparisons/kmeans``). The reference folder is ``$CSM_REFERENCE_DIR`` (either the
``reference`` folder or its ``scenes`` folder) or ``../shared/reference/scenes`` next to the
checkout.
"""

from __future__ import annotations

import os
import warnings
from pathlib import Path

from .provenance import REPO_ROOT

REF_PREFIX = "ref:"


class SceneUnavailable(Exception):
    """The scene cannot be found or loaded; the message says why."""


def reference_dir() -> Path | None:
    """The folder holding ``inputFiles/`` of the reference scenes, or None when absent."""
    env = os.environ.get("CSM_REFERENCE_DIR")
    if env:  # an explicit folder is the only one looked at
        candidates = [Path(env), Path(env) / "scenes"]
    else:
        candidates = [REPO_ROOT.parent / "shared" / "reference" / "scenes"]
    for c in candidates:
        if (c / "inputFiles").is_dir():
            return c
    return None


def reference_missing_message() -> str:
    env = os.environ.get("CSM_REFERENCE_DIR")
    if env:
        return "reference scenes not found: CSM_REFERENCE_DIR has no inputFiles/ folder (nor scenes/inputFiles/)"
    return ("reference scenes not found: ../shared/reference/scenes/inputFiles next to the checkout is absent "
            "(../shared is not on this machine); set CSM_REFERENCE_DIR to use another copy")


def resolve_scene_source(name: str) -> str:
    """The string `csm_ros.scenes.load_scene` understands for `name` (``ref:`` expanded)."""
    if not name.startswith(REF_PREFIX):
        return name
    root = reference_dir()
    if root is None:
        raise SceneUnavailable(reference_missing_message())
    rel = name[len(REF_PREFIX):]
    for candidate in (root / "inputFiles" / rel, root / "inputFiles" / f"{rel}.json", root / rel):
        if candidate.is_file():
            return str(candidate)
    raise SceneUnavailable(f"no reference scene '{rel}' under {root.name}/inputFiles")


def load_bench_scene(name: str):
    """(SceneSpec, notes): the scene and the warnings its loading raised (as strings)."""
    from csm_ros.scenes import SceneError, load_scene

    source = resolve_scene_source(name)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            scene = load_scene(source)
        except (SceneError, OSError) as exc:
            raise SceneUnavailable(str(exc)) from None
    return scene, sorted({str(w.message) for w in caught})
