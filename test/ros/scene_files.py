"""Tiny scene files for the ROS tests (a few hundred particles: fast to cluster and step)."""

from __future__ import annotations

from pathlib import Path


def write_tiny_scene(path: Path, size=(1.0, 0.2, 0.2), *, fracture: bool = True, params: dict | None = None) -> Path:
    """A floating bar (no gravity) of about 300 particles in 8 clusters; brittle when `fracture`;
    `params` adds scene parameter values (dotted names)."""
    sx, sy, sz = size
    lines = "    solver.gravity: [0.0, 0.0, 0.0]\n"
    if fracture:
        lines += "    fracture.enabled: true\n    fracture.toughness: 0.05\n"
    for k, v in (params or {}).items():
        lines += f"    {k}: {v}\n"
    path.write_text(
        f"name: {Path(path).stem}\n"
        "params:\n" + lines +
        "bodies:\n"
        "  - name: bar\n"
        f"    shape: {{type: box, size: [{sx}, {sy}, {sz}]}}\n"
        "    spacing: 0.05\n"
        "    mass: 0.01\n"
        "    clustering: {n_clusters: 8, neighbor_radius: 0.25}\n")
    return Path(path)
