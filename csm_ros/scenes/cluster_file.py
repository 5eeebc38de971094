"""Explicit-clusters files: cluster membership and weights written by another tool.

Two encodings, chosen by the file suffix.

Text (any suffix but ``.json``; e.g. ``clusters.txt``)::

    # comments start with '#', blank lines are ignored
    csm_clusters 1          # required first line: format name and version
    particles 1331          # optional: particle count the file was made for (checked)
    cluster 3               # a cluster with 3 members follows, one "index weight" per line
    0 1.0
    5 0.5
    17 0.25
    cluster 2
    5 1.0
    6 2.5e-3

JSON (``.json``)::

    {"format": "csm_clusters", "version": 1, "particles": 1331,
     "clusters": [{"particles": [0, 5, 17], "weights": [1.0, 0.5, 0.25]}, ...]}

(``format``, ``version`` and ``particles`` are optional in JSON.)

Indices are 0-based, body-local particle indices (the order of the body's particles: the
particle file's order, or the sampler's output order). Weights are the raw kernel weights
``w_ic`` (> 0, finite; not normalised). `write_cluster_file` writes every weight with Python's
shortest round-trip ``repr`` so a read after a write reproduces the weights bit for bit.

Validation (`read_cluster_file`): at least one cluster, no empty cluster, indices integral and in
``[0, particle_count)``, no particle twice in one cluster, weights finite and > 0, and every
particle in at least one cluster. Failures raise `SceneError` naming the file and the cluster.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from csm_ros.spec.errors import WHOLE_FILE, SceneError
from csm_ros.spec.scene import ClusterSet

FORMAT_NAME = "csm_clusters"
FORMAT_VERSION = 1


def read_cluster_file(path: str | os.PathLike, particle_count: int) -> ClusterSet:
    """Read and validate an explicit-clusters file for a body of `particle_count` particles."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SceneError(path, WHOLE_FILE, f"cannot read clusters file: {exc}") from None
    if path.suffix.lower() == ".json":
        clusters, declared = _parse_json(path, text)
    else:
        clusters, declared = _parse_text(path, text)
    if declared is not None and declared != particle_count:
        raise SceneError(
            path, "particles",
            f"file was written for {declared} particles, the body has {particle_count}",
        )
    return _validated(path, clusters, particle_count)


def write_cluster_file(path: str | os.PathLike, clusters: ClusterSet, particle_count: int | None = None) -> Path:
    """Write `clusters` (text format, or JSON when the suffix is ``.json``); returns the path."""
    path = Path(path)
    offsets = np.asarray(clusters.offsets, dtype=np.int64)
    members = np.asarray(clusters.particles, dtype=np.int64)
    weights = np.asarray(clusters.weights, dtype=np.float64)
    if particle_count is None and len(members):
        particle_count = int(members.max()) + 1
    if path.suffix.lower() == ".json":
        doc = {
            "format": FORMAT_NAME,
            "version": FORMAT_VERSION,
            "particles": particle_count,
            "clusters": [
                {
                    "particles": [int(i) for i in members[offsets[c]:offsets[c + 1]]],
                    "weights": [float(w) for w in weights[offsets[c]:offsets[c + 1]]],
                }
                for c in range(len(offsets) - 1)
            ],
        }
        path.write_text(json.dumps(doc) + "\n", encoding="utf-8")  # json writes floats with repr
        return path
    lines = [f"{FORMAT_NAME} {FORMAT_VERSION}"]
    if particle_count is not None:
        lines.append(f"particles {particle_count}")
    for c in range(len(offsets) - 1):
        lo, hi = int(offsets[c]), int(offsets[c + 1])
        lines.append(f"cluster {hi - lo}")
        lines.extend(f"{int(i)} {float(w)!r}" for i, w in zip(members[lo:hi], weights[lo:hi]))
    path.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return path


def _parse_text(path: Path, text: str):
    """-> (list of (line number, indices, weights) per cluster, declared particle count or None)."""
    rows = []
    for number, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].split()
        if line:
            rows.append((number, line))
    if not rows or rows[0][1] != [FORMAT_NAME, str(FORMAT_VERSION)]:
        got = " ".join(rows[0][1]) if rows else "an empty file"
        raise SceneError(path, "line 1", f"expected the header '{FORMAT_NAME} {FORMAT_VERSION}', got {got!r}")
    declared = None
    clusters: list[tuple[str, list, list]] = []
    k = 1
    if k < len(rows) and rows[k][1][0] == "particles":
        number, tokens = rows[k]
        declared = _int_token(path, f"line {number}", tokens[1] if len(tokens) == 2 else " ".join(tokens))
        k += 1
    while k < len(rows):
        number, tokens = rows[k]
        label = f"cluster {len(clusters)}"
        where = f"{label} (line {number})"
        if len(tokens) != 2 or tokens[0] != "cluster":
            raise SceneError(path, where, f"expected 'cluster <member count>', got {' '.join(tokens)!r}")
        n = _int_token(path, where, tokens[1])
        if n < 0:
            raise SceneError(path, where, f"member count must be >= 0, got {n}")
        body = rows[k + 1:k + 1 + n]
        if len(body) < n or any(len(t) != 2 for _, t in body):
            bad = next((num for num, t in body if len(t) != 2), None)
            detail = f"line {bad} is not 'index weight'" if bad else f"file ends after {len(body)} members"
            raise SceneError(path, where, f"expected {n} lines 'index weight': {detail}")
        indices = [_int_token(path, f"{label} (line {num})", t[0]) for num, t in body]
        weights = [_float_token(path, f"{label} (line {num})", t[1]) for num, t in body]
        clusters.append((where, indices, weights))
        k += 1 + n
    return clusters, declared


def _parse_json(path: Path, text: str):
    try:
        doc = json.loads(text)
    except ValueError as exc:
        raise SceneError(path, WHOLE_FILE, f"invalid JSON: {exc}") from None
    if not isinstance(doc, dict):
        raise SceneError(path, WHOLE_FILE, "expected a JSON object with a 'clusters' list")
    unknown = sorted(set(doc) - {"format", "version", "particles", "clusters"})
    if unknown:
        raise SceneError(path, unknown[0], "unknown key (allowed: format, version, particles, clusters)")
    if doc.get("format", FORMAT_NAME) != FORMAT_NAME or doc.get("version", FORMAT_VERSION) != FORMAT_VERSION:
        raise SceneError(path, "format", f"expected format '{FORMAT_NAME}' version {FORMAT_VERSION}")
    declared = doc.get("particles")
    if declared is not None and (isinstance(declared, bool) or not isinstance(declared, int)):
        raise SceneError(path, "particles", f"expected an integer, got {declared!r}")
    items = doc.get("clusters")
    if not isinstance(items, list):
        raise SceneError(path, "clusters", "expected a list of {particles: [...], weights: [...]}")
    clusters = []
    for c, item in enumerate(items):
        where = f"clusters[{c}]"
        if not isinstance(item, dict) or set(item) != {"particles", "weights"}:
            raise SceneError(path, where, "expected an object with exactly 'particles' and 'weights'")
        idx, wts = item["particles"], item["weights"]
        if not isinstance(idx, list) or not isinstance(wts, list) or len(idx) != len(wts):
            raise SceneError(path, where, "'particles' and 'weights' must be lists of equal length")
        for i in idx:
            if isinstance(i, bool) or not isinstance(i, int):
                raise SceneError(path, f"{where}.particles", f"expected integer indices, got {i!r}")
        for w in wts:
            if isinstance(w, bool) or not isinstance(w, (int, float)):
                raise SceneError(path, f"{where}.weights", f"expected numbers, got {w!r}")
        try:
            weights = [float(w) for w in wts]
        except OverflowError:  # an integer beyond the float range
            raise SceneError(path, f"{where}.weights", "weights must be finite, got a huge integer") from None
        clusters.append((where, list(idx), weights))
    return clusters, declared


def _int_token(path: Path, where: str, token: str) -> int:
    try:
        return int(token)
    except ValueError:
        raise SceneError(path, where, f"expected an integer, got {token!r}") from None


def _float_token(path: Path, where: str, token: str) -> float:
    try:
        return float(token)
    except ValueError:
        raise SceneError(path, where, f"expected a number, got {token!r}") from None


def _validated(path: Path, clusters, particle_count: int) -> ClusterSet:
    if not clusters:
        raise SceneError(path, "clusters", "the file defines no cluster")
    for where, indices, weights in clusters:
        if not indices:
            raise SceneError(path, where, "empty cluster (no members)")
        # checked on the Python ints: an index beyond int64 must not reach NumPy
        bad = next((i for i in indices if not 0 <= i < particle_count), None)
        if bad is not None:
            raise SceneError(path, where, f"particle index {bad} out of range [0, {particle_count - 1}]")
        idx = np.asarray(indices, dtype=np.int64)
        w = np.asarray(weights, dtype=np.float64)
        if len(np.unique(idx)) != len(idx):
            values, counts = np.unique(idx, return_counts=True)
            raise SceneError(path, where, f"particle {int(values[counts > 1][0])} appears twice")
        bad = np.nonzero(~np.isfinite(w) | (w <= 0.0))[0]
        if len(bad):
            value = float(w[bad[0]])
            raise SceneError(
                path, where,
                f"weight of particle {int(idx[bad[0]])} must be finite and > 0, got {value!r}",
            )
    offsets = np.zeros(len(clusters) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(c[1]) for c in clusters])
    members = np.concatenate([np.asarray(c[1], dtype=np.int64) for c in clusters])
    weights = np.concatenate([np.asarray(c[2], dtype=np.float64) for c in clusters])
    covered = np.zeros(particle_count, dtype=bool)
    covered[members] = True
    if not covered.all():
        missing = np.nonzero(~covered)[0]
        raise SceneError(
            path, "clusters",
            f"{len(missing)} particle(s) are in no cluster (first: {int(missing[0])}); every "
            "particle must belong to at least one cluster",
        )
    return ClusterSet(offsets=offsets, particles=members, weights=weights)
