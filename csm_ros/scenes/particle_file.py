"""Plain-text particle files: whitespace-separated floats, three per particle (x y z) [m].

No header; blank lines and any line layout are allowed (the file is read as one stream of
numbers). As in the reference loader, reading stops at the first token that is not a number,
and a trailing incomplete triple is dropped (both with a warning). NaN/Inf values and files
without a single particle are refused.
"""

from __future__ import annotations

import os
import warnings

import numpy as np

from csm_ros.spec.errors import SceneError


def read_particle_file(path: str | os.PathLike, *, scene_file=None, key: str = "particles") -> np.ndarray:
    """Positions float64 [n, 3] from `path`.

    Errors are reported as `SceneError` against `scene_file` and `key` (the scene entry that
    named the file); `scene_file` defaults to the particle file itself.
    """
    where = scene_file if scene_file is not None else path
    try:
        with open(path, "rb") as fh:
            text = fh.read().decode("utf-8", errors="replace")
    except OSError as exc:
        raise SceneError(where, key, f"cannot read particle file '{path}': {exc.strerror or exc}") from None
    tokens = text.split()
    try:
        values = np.array(tokens, dtype=np.float64)
    except ValueError:
        values = _leading_numbers(tokens)
        warnings.warn(
            f"{path}: stopped reading at token {len(values) + 1} ({tokens[len(values)]!r}), "
            f"which is not a number",
            stacklevel=2,
        )
    if len(values) % 3:
        warnings.warn(f"{path}: {len(values)} numbers is not a multiple of 3; the last "
                      f"{len(values) % 3} ignored", stacklevel=2)
        values = values[: len(values) - len(values) % 3]
    if len(values) == 0:
        raise SceneError(where, key, f"particle file '{path}' holds no particles (expected 'x y z' per particle)")
    if not np.all(np.isfinite(values)):
        bad = int(np.nonzero(~np.isfinite(values))[0][0])
        raise SceneError(where, key, f"particle file '{path}': particle {bad // 3} has a NaN/Inf coordinate")
    return values.reshape(-1, 3)


def _leading_numbers(tokens: list[str]) -> np.ndarray:
    out = []
    for tok in tokens:
        try:
            out.append(float(tok))
        except ValueError:
            break
    return np.asarray(out, dtype=np.float64)


def write_particle_file(path: str | os.PathLike, positions: np.ndarray) -> None:
    """Write positions float64 [n, 3] as 'x y z' lines (repr floats: exact round trip)."""
    pts = np.asarray(positions, dtype=np.float64).reshape(-1, 3)
    with open(path, "w", encoding="utf-8") as fh:
        fh.writelines(f"{x!r} {y!r} {z!r}\n" for x, y, z in pts.tolist())
