#!/usr/bin/env python3
"""Render the reference C++'s outcome of the scenes the bundled ones mirror into
docs/scenes/reference/<scene>.png, beside our docs/scenes/<scene>.png (no ROS needed).

The input is a folder of trajectory dumps of the authors' reference (commit e53fde1) made with
the headless tool of ../shared/tools/refcpp (see docs/SCENES.md, **Pictures**): for each
reference scene NAME either a folder ``NAME/`` as ``refDump`` writes it (``x_NNNN.bin``,
``summary.txt``, ``frames.csv``) or ``NAME.npz`` (+ ``NAME_summary.txt``, ``NAME_frames.csv``)
as ``to_npz.py`` packs it. Each picture shows the dumped frame nearest to the scene's picture
time (`scene_pictures.PICTURE_TIMES`, in the same two views) coloured by piece. The dump holds
positions only, so pieces are the connected groups of particles closer than `PIECE_GAP`
particle spacings (the median nearest-neighbour distance at frame 0, `collisions.body_spacing`), the
largest first::

    scripts/reference_pictures.py DUMPS                   # every mirrored scene found in DUMPS
    scripts/reference_pictures.py DUMPS broken_heart -o /tmp/pictures
"""

from __future__ import annotations

import argparse
import csv
import re
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "scripts"))

from scene_pictures import DEFAULT_PICTURE, PICTURE_TIMES, draw_pieces  # noqa: E402

from csm_ros.solver.contact.collisions import body_spacing  # noqa: E402

#: bundled scene -> the reference scene file it mirrors (inputFiles/<name>.json)
REFERENCE_SCENES = {
    "broken_heart": "brokenHeart",
    "twisting_bar": "cubeTwistPlastic2",
    "twisting_bar_fracture": "cubeTwistPlasticFracture",
    "projectile_plate_brittle": "projectilePlateBrittleStrong",
    "projectile_plate_ductile": "projectilePlateDuctileStrong",
    "fracturing_ball": "fracturingBall",
    "drop_with_hold": "dropWithHold",
}
REFERENCE_COMMIT = "e53fde1"
#: The reference steps once per frame at the scene file's dt (this unless the file says "dt").
REFERENCE_DT = 1.0 / 60.0
#: Particles closer than this many particle spacings belong to one piece.
PIECE_GAP = 1.5
#: A piece of at least this many particles counts as large in the title.
LARGE_PIECE = 100


class DumpMissing(RuntimeError):
    pass


def _read_bin(path: Path) -> np.ndarray:
    raw = path.read_bytes()
    n = int(np.frombuffer(raw, np.int64, 1)[0])
    if len(raw) != 8 + 24 * n:
        raise ValueError(f"{path}: {len(raw)} bytes, not 8 + 24 * {n}")
    return np.frombuffer(raw, np.float64, 3 * n, offset=8).reshape(n, 3)


class Dump:
    """The frames of one reference dump (a refDump folder or a to_npz.py .npz)."""

    def __init__(self, dumps: Path, ref: str):
        folder, npz = dumps / ref, dumps / f"{ref}.npz"
        if folder.is_dir() and any(folder.glob("x_*.bin")):
            self._files = {int(p.stem[2:]): p for p in folder.glob("x_*.bin")}
            self._npz = None
            summary, frames = folder / "summary.txt", folder / "frames.csv"
        elif npz.is_file():
            self._npz = np.load(npz)
            self._files = {int(k[2:]): k for k in self._npz.files if re.fullmatch(r"x_\d+", k)}
            summary, frames = dumps / f"{ref}_summary.txt", dumps / f"{ref}_frames.csv"
        else:
            raise DumpMissing(f"no dump of {ref} in {dumps} (expected {ref}/x_NNNN.bin or {ref}.npz)")
        self.frames = sorted(self._files)
        self.dt = REFERENCE_DT
        if summary.is_file():
            m = re.search(r"HL params: dt=([0-9.eE+-]+)", summary.read_text())
            if m:
                self.dt = float(m.group(1))
        self.clusters: dict[int, int] = {}
        if frames.is_file():
            with frames.open() as f:
                self.clusters = {int(r["frame"]): int(r["clusters"]) for r in csv.DictReader(f)}

    def positions(self, frame: int) -> np.ndarray:
        key = self._files[frame]
        x = _read_bin(key) if self._npz is None else self._npz[key]
        return np.asarray(x, np.float64)


def _close_pairs(x: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs (i < j) of the points of `x` closer than `radius` (a uniform grid of cells
    `radius` wide, each point against the 27 cells around its own)."""
    cell = np.floor((x - x.min(axis=0)) / radius).astype(np.int64) + 1
    dims = cell.max(axis=0) + 2
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    order = np.argsort(key, kind="stable")
    sorted_key = key[order]
    firsts, seconds = [], []
    for dx in (-1, 0, 1):
        for dy in (-1, 0, 1):
            for dz in (-1, 0, 1):
                other = key + (dx * dims[1] + dy) * dims[2] + dz
                start = np.searchsorted(sorted_key, other, "left")
                count = np.searchsorted(sorted_key, other, "right") - start
                total = int(count.sum())
                if total == 0:
                    continue
                i = np.repeat(np.arange(len(x)), count)
                within = np.arange(total) - np.repeat(np.cumsum(count) - count, count)
                j = order[np.repeat(start, count) + within]
                keep = (i < j) & (np.einsum("ij,ij->i", x[i] - x[j], x[i] - x[j]) < radius * radius)
                firsts.append(i[keep])
                seconds.append(j[keep])
    if not firsts:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    return np.concatenate(firsts), np.concatenate(seconds)


def pieces_by_distance(x: np.ndarray, radius: float) -> np.ndarray:
    """Piece id of each point: connected groups of points closer than `radius`, numbered by
    decreasing size (0: the largest)."""
    if len(x) == 0:
        return np.zeros(0, np.int64)
    i, j = _close_pairs(x, radius)
    label = np.arange(len(x))
    while True:  # hook roots onto smaller roots, then compress fully, until no pair disagrees
        a, b = label[i], label[j]
        differ = a != b
        if not differ.any():
            break
        np.minimum.at(label, np.maximum(a[differ], b[differ]), np.minimum(a[differ], b[differ]))
        while True:
            jumped = label[label]
            if np.array_equal(jumped, label):
                break
            label = jumped
    _, inverse, sizes = np.unique(label, return_inverse=True, return_counts=True)
    rank = np.empty(len(sizes), np.int64)
    rank[np.argsort(-sizes, kind="stable")] = np.arange(len(sizes))
    return rank[inverse]


def render_reference(name: str, dumps: Path, out_dir: Path, *, dpi: int = 80) -> dict:
    """Write ``out_dir/<name>.png`` of the reference outcome of bundled scene `name` from the
    dump in `dumps`. Returns a summary (frame, time, particles, clusters, pieces)."""
    ref = REFERENCE_SCENES[name]
    dump = Dump(dumps, ref)
    picture_time, views = PICTURE_TIMES.get(name, DEFAULT_PICTURE)
    wanted = round(picture_time / dump.dt)
    frame = min(dump.frames, key=lambda f: (abs(f - wanted), -f))
    x = dump.positions(frame)
    if not np.all(np.isfinite(x)):
        raise RuntimeError(f"{ref}: non-finite positions at frame {frame}")
    spacing = body_spacing(dump.positions(0) if 0 in dump.frames else x)
    pieces = pieces_by_distance(x, PIECE_GAP * spacing)
    sizes = np.bincount(pieces)
    count, large = len(sizes), int((sizes >= LARGE_PIECE).sum())
    clusters = dump.clusters.get(frame)
    title = (f"reference C++ ({REFERENCE_COMMIT})  {ref}.json   t = {frame * dump.dt:.2f} s   "
             f"{count} piece{'s' if count != 1 else ''} (by distance; {large} of >= {LARGE_PIECE} particles)\n"
             f"({len(x)} particles" + (f", {clusters} clusters)" if clusters is not None else ")"))
    path = out_dir / f"{name}.png"
    outside = draw_pieces(x, pieces, path, views=views, title=title, dpi=dpi)
    return {"scene": name, "reference": ref, "frame": frame, "wanted_frame": wanted, "time": frame * dump.dt,
            "particles": len(x), "clusters": clusters, "pieces": count, "large_pieces": large,
            "largest": sizes[:3].tolist(), "spacing": spacing, "outside": outside, "png": path,
            "png_kb": path.stat().st_size / 1024.0}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dumps", help="folder of reference dumps (refDump folders NAME/ or to_npz.py NAME.npz)")
    ap.add_argument("scenes", nargs="*", help=f"bundled scene names (default: {', '.join(REFERENCE_SCENES)})")
    ap.add_argument("-o", "--output", default=str(ROOT / "docs" / "scenes" / "reference"), help="output folder")
    ap.add_argument("--dpi", type=int, default=80)
    args = ap.parse_args(argv)
    unknown = [n for n in args.scenes if n not in REFERENCE_SCENES]
    if unknown:
        ap.error(f"no reference scene for {', '.join(unknown)}; mirrored: {', '.join(REFERENCE_SCENES)}")
    dumps = Path(args.dumps)
    if not dumps.is_dir():
        print(f"error: {dumps} is not a folder of reference dumps; make them with the reference C++ "
              "(../shared/tools/refcpp, see docs/SCENES.md, Pictures)", file=sys.stderr)
        return 2
    names = args.scenes or [n for n in REFERENCE_SCENES
                            if (dumps / REFERENCE_SCENES[n]).is_dir() or (dumps / f"{REFERENCE_SCENES[n]}.npz").is_file()]
    if not names:
        print(f"error: no dump of {', '.join(f'{r}' for r in REFERENCE_SCENES.values())} in {dumps}",
              file=sys.stderr)
        return 2
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    for name in names:
        try:
            s = render_reference(name, dumps, out, dpi=args.dpi)
        except DumpMissing as exc:
            print(f"error: {exc}", file=sys.stderr)
            return 2
        note = "" if s["frame"] == s["wanted_frame"] else f"  (nearest dumped frame to {s['wanted_frame']})"
        print(f"{name:26s} {s['reference']:30s} frame={s['frame']:4d} t={s['time']:6.2f} s  "
              f"particles={s['particles']:6d}  clusters={s['clusters']}  pieces={s['pieces']:4d} "
              f"(large {s['large_pieces']}, largest {s['largest']})  {s['png']} ({s['png_kb']:.0f} KB){note}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
