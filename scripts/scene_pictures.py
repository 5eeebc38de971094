#!/usr/bin/env python3
"""Render the pictures of the bundled scenes into docs/scenes/<scene>.png (no ROS needed).

Each scene runs headless on the CPU (or --device) for its own simulated time (`PICTURE_TIMES`,
or --time), then one PNG shows the particles coloured by fragment id in two views (at most
`MAX_DRAWN` of them), with the scene name, the simulated time and the fragment count in the
title::

    scripts/scene_pictures.py                     # every bundled scene
    scripts/scene_pictures.py twisting_bar pile   # some of them
    scripts/scene_pictures.py --time 2.5 bar -o /tmp/pictures
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from csm_ros.render import fragment_colors, render_points  # noqa: E402
from csm_ros.scenes import list_scenes, load_scene  # noqa: E402
from csm_ros.solver import Simulation, scene_params  # noqa: E402

#: scene -> (simulated time of the picture [s], views)
PICTURE_TIMES: dict[str, tuple[float, tuple[str, str]]] = {
    "bar": (1.5, ("3d", "xy")),
    "broken_heart": (8.0, ("3d", "xy")),
    "twisting_bar": (10.0, ("3d", "yz")),
    "twisting_bar_fracture": (8.0, ("3d", "xy")),
    "projectile_plate_brittle": (1.5, ("3d", "xy")),
    "projectile_plate_ductile": (3.5, ("3d", "xy")),
    "fracturing_ball": (1.6, ("3d", "xy")),
    "drop_with_hold": (4.0, ("3d", "xy")),
    "pile": (3.0, ("3d", "xy")),
}
DEFAULT_PICTURE = (2.0, ("3d", "xy"))
#: Larger clouds are drawn from a fixed random subset of this many particles (PNG size).
MAX_DRAWN = 8000


def draw_pieces(positions: np.ndarray, pieces: np.ndarray, path: Path, *, views: tuple[str, str],
                title: str, dpi: int = 80) -> int:
    """Write the PNG `path` of `positions` coloured by piece id `pieces` in `views`, framed on
    the bulk of the particles and drawn from at most `MAX_DRAWN` of them; returns how many
    particles fell outside the view (noted under `title`)."""
    colors = fragment_colors(pieces)
    # the view spans the bulk of the particles: a few fast chips far away would shrink the rest
    low, high = np.percentile(positions, 0.2, axis=0), np.percentile(positions, 99.8, axis=0)
    pad = 0.15 * (high - low).max()
    low, high = low - pad, high + pad
    shown = np.all((positions >= low) & (positions <= high), axis=1)
    outside = int((~shown).sum())
    positions, colors = positions[shown], colors[shown]
    if len(positions) > MAX_DRAWN:
        keep = np.sort(np.random.default_rng(0).choice(len(positions), MAX_DRAWN, replace=False))
        positions, colors = positions[keep], colors[keep]
    if outside:
        title += f"\n{outside} particle{'s' if outside != 1 else ''} outside the view"
    render_points(positions, str(path), colors=colors, views=views,
                  title=title, size_inches=5.0, dpi=dpi, bounds=(low, high))
    return outside


def render_scene(name: str, out_dir: Path, *, sim_time: float | None = None, device: str = "cpu",
                 dpi: int = 80) -> dict:
    """Run bundled scene `name` for `sim_time` [s] (default: `PICTURE_TIMES`) and write
    ``out_dir/<name>.png``. Returns a summary (steps, fragments, wall time per step [ms])."""
    default_time, views = PICTURE_TIMES.get(name, DEFAULT_PICTURE)
    sim_time = default_time if sim_time is None else sim_time
    scene = load_scene(name)
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": device}))
    steps = max(0, round(sim_time / sim.params.solver_dt))
    start = time.perf_counter()
    report = None
    for _ in range(steps):
        report = sim.step()
    wall = time.perf_counter() - start
    fields = sim.point_fields()
    fragments = int(len(np.unique(fields["fragment"])))
    positions = sim.positions()
    if not np.all(np.isfinite(positions)):
        raise RuntimeError(f"{name}: non-finite positions at t = {sim.time:.3f} s")
    path = out_dir / f"{name}.png"
    title = (f"{name}   t = {sim.time:.2f} s   {fragments} fragment{'s' if fragments != 1 else ''}   "
             f"({sim.particle_count} particles, {sim.cluster_count} clusters)")
    outside = draw_pieces(positions, fields["fragment"], path, views=views, title=title, dpi=dpi)
    return {"scene": name, "time": sim.time, "steps": steps, "fragments": fragments,
            "particles": sim.particle_count, "clusters": sim.cluster_count,
            "ms_per_step": 1e3 * wall / max(steps, 1), "fractures_last_step": len(report.fractures) if report else 0,
            "outside": outside, "png": path, "png_kb": path.stat().st_size / 1024.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenes", nargs="*", help="bundled scene names (default: all)")
    ap.add_argument("-o", "--output", default=str(ROOT / "docs" / "scenes"), help="output folder")
    ap.add_argument("--time", type=float, default=None, help="simulated time [s] for every scene")
    ap.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N | auto")
    ap.add_argument("--dpi", type=int, default=80)
    args = ap.parse_args(argv)
    names = args.scenes or list_scenes()
    unknown = [n for n in names if n not in list_scenes()]
    if unknown:
        ap.error(f"unknown scene(s) {', '.join(unknown)}; available: {', '.join(list_scenes())}")
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        s = render_scene(name, out, sim_time=args.time, device=args.device, dpi=args.dpi)
        print(f"{name:26s} t={s['time']:6.2f} s  steps={s['steps']:4d}  fragments={s['fragments']:4d}  "
              f"particles={s['particles']:6d}  clusters={s['clusters']:4d}  {s['ms_per_step']:6.1f} ms/step  "
              f"{s['png']} ({s['png_kb']:.0f} KB)", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
