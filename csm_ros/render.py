"""Particle pictures: NumPy arrays to a PNG with matplotlib (Agg backend; no display, no ROS).

The one renderer of the project: `csm_snapshot` (csm_ros.ros.snapshot) draws received clouds
with it and ``scripts/scene_pictures.py`` draws the bundled scenes' pictures::

    from csm_ros.render import fragment_colors, render_points

    render_points(sim.positions(), "bar.png", colors=fragment_colors(fields["fragment"]),
                  views=("3d", "xy"), title="bar  t = 1.00 s")
"""

from __future__ import annotations

from typing import Sequence

import numpy as np

#: Projections: name -> (horizontal axis, vertical axis) indices, or None for a 3-D scatter
#: (x right, z into the page, y up).
VIEWS = {"xy": (0, 1), "xz": (0, 2), "yz": (2, 1), "3d": None}

#: Distinct colours (0xRRGGBB) cycled by fragment id (also the packed rgb of published clouds).
FRAGMENT_PALETTE = np.array([
    0x4E79A7, 0xF28E2B, 0xE15759, 0x76B7B2, 0x59A14F, 0xEDC948,
    0xB07AA1, 0xFF9DA7, 0x9C755F, 0xBAB0AC, 0x1F77B4, 0x17BECF,
], dtype="<u4")


def fragment_colors(fragment: np.ndarray) -> np.ndarray:
    """float64 [N, 3] red, green, blue in [0, 1] of each fragment id (`FRAGMENT_PALETTE`)."""
    bits = FRAGMENT_PALETTE[np.mod(np.asarray(fragment, np.int64), len(FRAGMENT_PALETTE))]
    rgb = np.stack([(bits >> 16) & 0xFF, (bits >> 8) & 0xFF, bits & 0xFF], axis=-1)
    return rgb.astype(np.float64) / 255.0


def render_points(positions: np.ndarray, path: str, *, colors: np.ndarray | None = None,
                  values: np.ndarray | None = None, value_label: str = "", cmap: str = "viridis",
                  views: Sequence[str] = ("xy",), title: str | None = None,
                  size_inches: float = 6.0, dpi: int = 100, point_size: float | None = None,
                  bounds: tuple[np.ndarray, np.ndarray] | None = None) -> None:
    """Write a PNG of particles, one panel per view side by side.

    Args:
        positions: [N, 3] particle positions [m].
        path: output file (.png).
        colors: optional [N, 3] rgb in [0, 1] (e.g. `fragment_colors`).
        values: optional [N] scalars drawn with `cmap` and a colour bar labelled `value_label`
            (ignored when `colors` is given). Neither: black points.
        views: names from `VIEWS`; each panel is ``size_inches`` square.
        title: figure title.
        point_size: marker area [pt^2] (default: scaled down with the particle count).
        bounds: optional (low (3,), high (3,)) [m] fixing the axis limits (default: the data).
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    views = tuple(views)
    for view in views:
        if view not in VIEWS:
            raise ValueError(f"unknown view '{view}' (use {', '.join(VIEWS)})")
    if not views:
        raise ValueError("give at least one view")
    xyz = np.asarray(positions, np.float64).reshape(-1, 3)
    n = len(xyz)
    kw: dict = {}
    if colors is not None and n:
        kw["c"] = np.asarray(colors, np.float64).reshape(n, 3)
    elif values is not None and n:
        kw["c"] = np.asarray(values, np.float64).reshape(n)
        kw["cmap"] = cmap
    else:
        kw["c"] = "k"
    if bounds is not None:
        lo, hi = (np.asarray(b, np.float64).reshape(3) for b in bounds)
    elif n:
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
    else:
        lo, hi = np.zeros(3), np.ones(3)
    span = np.maximum(hi - lo, 1e-3 * max(float((hi - lo).max()), 1e-9))
    s = point_size if point_size is not None else max(0.5, min(8.0, 20000.0 / max(n, 1)))

    fig = Figure(figsize=(size_inches * len(views), size_inches), dpi=dpi)
    FigureCanvasAgg(fig)
    art = ax = None
    for k, view in enumerate(views):
        if VIEWS[view] is None:
            ax = fig.add_subplot(1, len(views), k + 1, projection="3d")
            art = ax.scatter(xyz[:, 0], xyz[:, 2], xyz[:, 1], s=s, linewidths=0, depthshade=False, **kw)
            ax.set_xlabel("x [m]")
            ax.set_ylabel("z [m]")
            ax.set_zlabel("y [m]")
            ax.set_xlim(lo[0], lo[0] + span[0])
            ax.set_ylim(lo[2], lo[2] + span[2])
            ax.set_zlim(lo[1], lo[1] + span[1])
            ax.set_box_aspect(span[[0, 2, 1]])
        else:
            i, j = VIEWS[view]
            ax = fig.add_subplot(1, len(views), k + 1)
            art = ax.scatter(xyz[:, i], xyz[:, j], s=s, linewidths=0, **kw)
            pad = 0.03 * max(span[i], span[j])
            ax.set_xlim(lo[i] - pad, lo[i] + span[i] + pad)
            ax.set_ylim(lo[j] - pad, lo[j] + span[j] + pad)
            ax.set_aspect("equal", adjustable="box")
            ax.set_xlabel(f"{'xyz'[i]} [m]")
            ax.set_ylabel(f"{'xyz'[j]} [m]")
            ax.set_title(view, fontsize="small")
    if "cmap" in kw:
        fig.colorbar(art, ax=ax, shrink=0.7, label=value_label)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path)
