"""``csm_bench conformance``: positions and fracture statistics against the reference's own runs.

For every run under the reference ``runs/`` folder (beside ``scenes/``: ``NAME.npz`` with
positions at frames 0, 5, ..., 120, 200, 300 and the reference's frame-0 clusters,
``NAME_frames.csv``, ``NAME_summary.txt``) the scene ``inputFiles/NAME.json`` is loaded, its
body is given the reference's clusters exactly (members and raw weights; rest offsets, masses
and A_qq are derived from them as the reference does), and it runs one step per frame with the
chosen solver profile (``solver.profile``: ``reference_2016`` or ``csm``) and precision
(``solver.precision``: ``float32`` or ``float64``; the reference runs in double). Printed per matched
frame: the relative RMS error (RMS particle distance / frame-0 bounding-box diagonal), while
the particle count equals the reference's; then the topology-change statistics side by side
(first change frame, number of change frames, particles and clusters at frames 120/200/300).
Fracture is chaotic (a split's outcome depends on round-off), so with ``--repeats N`` the run
is repeated N - 1 times from positions perturbed by `PERTURBATION` x the bounding-box diagonal
(Gaussian, seeds 1..N-1) and the statistics of every repeat are listed with their range.
"""

from __future__ import annotations

import argparse
import csv
import re
import time
from pathlib import Path

import numpy as np

from csm_ros.spec.params import PRECISIONS

from .scene_source import SceneUnavailable, load_bench_scene, reference_dir

#: Frames whose particle and cluster counts are compared.
COUNT_FRAMES = (120, 200, 300)
PROFILES = ("reference_2016", "csm")
#: Standard deviation of the start-position perturbation of a repeat, relative to the diagonal.
PERTURBATION = 1e-7


def runs_dir() -> Path | None:
    """The reference ``runs/`` folder (beside the scenes folder), or None when absent."""
    scenes = reference_dir()
    if scenes is None:
        return None
    for c in (scenes.parent / "runs", scenes / "runs"):
        if c.is_dir():
            return c
    return None


def run_names(root: Path, pattern: str | None = None) -> list[str]:
    """Names of the runs in `root` (an ``.npz`` each), optionally those containing `pattern`."""
    names = sorted(p.stem for p in root.glob("*.npz"))
    return [n for n in names if pattern is None or pattern in n]


def load_run(root: Path, name: str) -> dict:
    """The reference run `name`: frames {frame: float32 [P, 3]}, the frame-0 `ClusterSet` (with
    the radius of the reference's final clustering attempt where the summary names it),
    per-frame counts {frame: (particles, clusters)} and the topology-change frames."""
    from csm_ros.scenes import ClusterSet

    data = np.load(root / f"{name}.npz")
    frames = {int(k[2:]): data[k] for k in data.files if k.startswith("x_")}
    clusters = ClusterSet(offsets=np.asarray(data["cluster_offsets"], np.int64),
                          particles=np.asarray(data["cluster_members"], np.int64),
                          weights=np.asarray(data["cluster_weights"], np.float64))
    counts = {0: (len(frames[0]), clusters.cluster_count)}
    csv_path = root / f"{name}_frames.csv"
    if csv_path.is_file():
        with open(csv_path, newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                counts[int(row["frame"])] = (int(row["particles"]), int(row["clusters"]))
    changes = []
    summary = root / f"{name}_summary.txt"
    if summary.is_file():
        text = summary.read_text(encoding="utf-8")
        changes = [int(m.group(1)) for m in re.finditer(r"change frame=(\d+)", text)]
        # the radius of the reference's last clustering attempt (its proxy spheres' radius)
        radius = re.search(r"neighborRadius\(final\)=([0-9.eE+-]+)", text)
        if radius:
            clusters.neighbor_radius = float(radius.group(1))
    return {"frames": frames, "clusters": clusters, "counts": counts, "changes": changes}


def change_stats(counts: dict[int, tuple[int, int]], changes: list[int] | None = None) -> dict:
    """First change frame, number of change frames, counts at `COUNT_FRAMES` from per-frame counts
    (`changes`: the change frames when listed separately)."""
    if changes is None:
        frames = sorted(counts)
        changes = [f for a, f in zip(frames, frames[1:]) if counts[f] != counts[a]]
    out = {"first_change": changes[0] if changes else None, "change_frames": len(changes)}
    for f in COUNT_FRAMES:
        out[f"particles_{f}"], out[f"clusters_{f}"] = counts.get(f, (None, None))
    return out


#: The first change of one of our runs must lie within this many frames of the reference's.
FIRST_CHANGE_MARGIN = 2
#: The keys judged against the reference's own spread (besides the first change).
SPREAD_KEYS = ("particles_300", "clusters_300")


def load_spread(folder: Path, name: str, frames: int) -> tuple[list[dict], list[str]]:
    """The change statistics of the reference's own repeated runs of `name` (e.g. from
    perturbed starts): one per sub-folder of ``folder/name`` holding a refDump output
    (``frames.csv``, ``summary.txt``: ../shared/tools/refcpp). Returns (statistics, notes on
    folders left out: a run that ended before `frames`)."""
    base = folder / name
    stats, notes = [], []
    if not base.is_dir():
        return stats, notes
    for d in sorted(p for p in base.iterdir() if (p / "frames.csv").is_file()):
        counts = {}
        with open(d / "frames.csv", newline="", encoding="utf-8") as f:
            for row in csv.DictReader(f):
                counts[int(row["frame"])] = (int(row["particles"]), int(row["clusters"]))
        if max(counts, default=0) < frames:
            notes.append(f"{d.name}: ended at frame {max(counts, default=0)}")
            continue
        summary = (d / "summary.txt").read_text(encoding="utf-8") if (d / "summary.txt").is_file() else ""
        changes = [int(m.group(1)) for m in re.finditer(r"change frame=(\d+)", summary)]
        stats.append(change_stats({f: c for f, c in counts.items() if f <= frames},
                                  [c for c in changes if c <= frames]))
    return stats, notes


def spread_verdict(ours: list[dict], theirs: list[dict]) -> dict:
    """Our runs against the reference's own runs: how many of ours have their first change within
    `FIRST_CHANGE_MARGIN` frames of theirs (none where none of theirs changes) and each of
    `SPREAD_KEYS` within their range, and the median of ours per key. ``inside``: the first
    change of every one of ours within the margin and, for each key, the median of ours within
    their range (a range of 10 samples holds a whole second sample of 10 from the same
    distribution only about a quarter of the time, so every run inside would be too strict).
    Returns {key: [lo, hi] of theirs, "<key>_inside": count, "<key>_median": ours, "runs",
    "reference_runs", "inside"}."""
    out = {"runs": len(ours), "reference_runs": len(theirs)}
    firsts = [t["first_change"] for t in theirs]
    changed = [f for f in firsts if f is not None]

    def first_ok(f):
        if not changed:
            return f is None
        return f is not None and min(changed) - FIRST_CHANGE_MARGIN <= f <= max(changed) + FIRST_CHANGE_MARGIN
    out["first_change"] = [min(changed), max(changed)] if changed else None
    out["first_change_inside"] = sum(first_ok(o["first_change"]) for o in ours)
    inside = bool(ours) and bool(theirs) and out["first_change_inside"] == len(ours)
    for key in SPREAD_KEYS:
        vals = [t[key] for t in theirs if t[key] is not None]
        lo, hi = (min(vals), max(vals)) if vals else (None, None)
        mine = [o[key] for o in ours if o[key] is not None]
        median = float(np.median(mine)) if mine else None
        out[key] = [lo, hi]
        out[f"{key}_inside"] = sum(lo is not None and o[key] is not None and lo <= o[key] <= hi for o in ours)
        out[f"{key}_median"] = median
        inside = inside and lo is not None and median is not None and lo <= median <= hi
    out["inside"] = inside
    return out


def relative_rms(x: np.ndarray, ref: np.ndarray, diag: float) -> float:
    """RMS particle distance between x and ref [P, 3] divided by `diag`."""
    d = np.asarray(x, np.float64) - np.asarray(ref, np.float64)
    return float(np.sqrt(np.mean(np.sum(d * d, axis=1))) / diag)


def conformance_scene(name: str, clusters, profile: str, device: str, precision: str = "float32"):
    """The reference scene `name` with `clusters` imported, `profile` and `precision` set:
    (scene, params, notes)."""
    from csm_ros.solver.step.simulation import scene_params

    scene, notes = load_bench_scene(f"ref:{name}")
    if len(scene.bodies) != 1:
        raise SceneUnavailable(f"{name}: {len(scene.bodies)} bodies; the runs hold one body's clusters")
    scene.bodies[0].clusters = clusters
    params = scene_params(scene, overrides={"solver.device": device, "solver.profile": profile,
                                            "solver.precision": precision})
    return scene, params, notes


def run_conformance_one(root: Path, name: str, *, profile: str, device: str, frames: int,
                        perturb_seed: int | None = None, precision: str = "float32") -> dict:
    """One run: per-frame errors while the particle count matches, and the change statistics
    (`perturb_seed`: start from positions perturbed by `PERTURBATION`, see the module docstring)."""
    from csm_ros.solver import Simulation

    ref = load_run(root, name)
    scene, params, notes = conformance_scene(name, ref["clusters"], profile, device, precision)
    sim = Simulation(scene, params)
    x0 = ref["frames"][0]
    if sim.particle_count != len(x0):
        raise SceneUnavailable(f"{name}: {sim.particle_count} particles, the reference has {len(x0)}")
    lo, hi = x0.min(axis=0), x0.max(axis=0)
    diag = float(np.linalg.norm(hi - lo))
    if perturb_seed is not None:
        n = sim.particle_count
        x = sim.state.particle_q.numpy()
        x[:n] += np.random.default_rng(perturb_seed).normal(scale=PERTURBATION * diag, size=(n, 3))
        sim.state.particle_q.assign(x)
    last = min(frames, max(ref["frames"]))
    errors, counts = {}, {0: (sim.particle_count, sim.cluster_count)}
    errors[0] = relative_rms(sim.positions(), x0, diag)
    t0 = time.perf_counter()
    for f in range(1, last + 1):
        report = sim.step()
        counts[f] = (report.particle_count, report.cluster_count)
        if f in ref["frames"] and counts[f][0] == len(ref["frames"][f]) and counts[f][0] == len(x0):
            errors[f] = relative_rms(sim.positions(), ref["frames"][f], diag)
    wall = time.perf_counter() - t0
    ours = change_stats(counts)
    theirs = change_stats({f: c for f, c in ref["counts"].items() if f <= last}, [c for c in ref["changes"] if c <= last])
    first = theirs["first_change"]
    before = [e for f, e in errors.items() if first is None or f < first]
    return {
        "run": name, "profile": profile, "precision": precision, "frames": last, "particles": len(x0), "clusters": ref["clusters"].cluster_count,
        "bbox_diagonal": diag, "errors": {int(f): e for f, e in sorted(errors.items())},
        "max_error_before_change": max(before) if before else None,
        "ours": ours, "reference": theirs, "wall_s": wall, "notes": notes,
    }


def run_conformance(*, profiles, device: str, frames: int, pattern: str | None = None, repeats: int = 1,
                    precisions=("float32",), spread: Path | None = None) -> dict:
    """Every run (and profile, precision); `spread`: a folder of the reference's own repeated
    runs (`load_spread`), which our repeats are judged against (`spread_verdict`)."""
    root = runs_dir()
    if root is None:
        return {"available": False, "runs": [],
                "message": "reference runs not found: no runs/ folder beside the reference scenes "
                           "(../shared/reference or CSM_REFERENCE_DIR)"}
    rows = []
    for name in run_names(root, pattern):
        for profile in profiles:
            for precision in precisions:
                label = variant(profile, precision)
                try:
                    r = run_conformance_one(root, name, profile=profile, device=device, frames=frames,
                                            precision=precision)
                except SceneUnavailable as exc:
                    rows.append({"run": name, "profile": profile, "precision": precision, "skipped": str(exc)})
                    print(f"# {name}: skipped ({exc})", flush=True)
                    continue
                theirs, notes = load_spread(spread, name, r["frames"]) if spread is not None else ([], [])
                if (r["reference"]["first_change"] is not None or theirs) and repeats > 1:
                    r["repeats"] = [r["ours"]] + [
                        run_conformance_one(root, name, profile=profile, device=device, frames=frames,
                                            perturb_seed=k, precision=precision)["ours"] for k in range(1, repeats)]
                if theirs:
                    r["reference_spread"] = theirs
                    r["spread_notes"] = notes
                    r["verdict"] = spread_verdict(r.get("repeats", [r["ours"]]), theirs)
                rows.append(r)
                print(f"# {name} [{label}]: worst error before the first change "
                      f"{r['max_error_before_change']:.3g}, {r['wall_s']:.1f} s", flush=True)
    return {"available": True, "device": device, "frames": frames, "repeats": repeats, "perturbation": PERTURBATION,
            "first_change_margin": FIRST_CHANGE_MARGIN, "runs": rows}


def variant(profile: str, precision: str) -> str:
    """How a run's profile and precision are labelled (the precision only when not float32)."""
    return profile if precision == "float32" else f"{profile} {precision}"


def conformance_text(result: dict) -> str:
    from .report import fmt, table

    if not result["available"]:
        return f"# {result['message']}"
    parts = []
    done = [r for r in result["runs"] if "skipped" not in r]
    frames = sorted({f for r in done for f in r["errors"]})
    if done:
        cols = ["frame"] + [f"{r['run']} [{variant(r['profile'], r['precision'])}]" for r in done]
        rows = [[f] + [r["errors"].get(f, float("nan")) for r in done] for f in frames]
        parts.append("relative RMS error (RMS distance / frame-0 bbox diagonal; '-': counts differ)")
        parts.append(table(cols, rows))
        keys = ["first_change", "change_frames"] + [f"{k}_{f}" for f in COUNT_FRAMES for k in ("particles", "clusters")]
        srows = []
        for r in done:
            srows.append([r["run"], variant(r["profile"], r["precision"]), fmt(r["max_error_before_change"])] +
                         [f"{fmt(r['ours'][k])} / {fmt(r['reference'][k])}" for k in keys])
        parts.append("\ntopology changes (ours / reference)")
        parts.append(table(["run", "profile", "worst error before change"] + keys, srows))
        for r in done:
            if "repeats" not in r:
                continue
            rows = [[k + 1] + [rep[key] for key in keys] for k, rep in enumerate(r["repeats"])]
            spans = []
            for key in keys:
                vals = [rep[key] for rep in r["repeats"] if rep[key] is not None]
                spans.append(f"{min(vals)}..{max(vals)}" if vals else "-")
            rows.append(["range"] + spans)
            rows.append(["reference"] + [r["reference"][key] for key in keys])
            parts.append(f"\n{r['run']} [{variant(r['profile'], r['precision'])}]: {len(r['repeats'])} runs (1: unperturbed; others from "
                         f"positions perturbed by {PERTURBATION:g} x the diagonal)")
            parts.append(table(["run"] + keys, rows))
    judged = [r for r in done if "verdict" in r]
    if judged:
        cols = ["run", "profile", "first change (theirs)", "inside"] + \
            [f"{k} (theirs)" for k in SPREAD_KEYS] + [f"{k} ours: inside, median" for k in SPREAD_KEYS] + ["verdict"]
        rows = []
        for r in judged:
            v = r["verdict"]
            span = lambda x: "-" if x is None else f"{x[0]}..{x[1]}"  # noqa: E731
            rows.append([r["run"], variant(r["profile"], r["precision"]), span(v["first_change"]),
                         f"{v['first_change_inside']}/{v['runs']}"] + [span(v[k]) for k in SPREAD_KEYS] +
                        [f"{v[k + '_inside']}/{v['runs']}, {v[k + '_median']:g}" for k in SPREAD_KEYS] +
                        ["inside" if v["inside"] else "not inside"])
        parts.append(f"\nagainst the reference's own runs (theirs: {judged[0]['verdict']['reference_runs']} or as listed; inside: "
                     f"every first change within {FIRST_CHANGE_MARGIN} frames of theirs, our median count within their range)")
        parts.append(table(cols, rows))
    for r in result["runs"]:
        if "skipped" in r:
            parts.append(f"# {r['run']} [{variant(r['profile'], r['precision'])}]: skipped ({r['skipped']})")
    return "\n".join(parts)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--profile", action="append", choices=PROFILES, default=None,
                        help="solver profile (repeat for several; default reference_2016)")
    parser.add_argument("--precision", action="append", choices=PRECISIONS, default=None,
                        help="solver.precision (repeat for both; default float32)")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N | auto")
    parser.add_argument("--frames", type=int, default=300, help="frames to run (the runs hold up to 300)")
    parser.add_argument("--run", default=None, metavar="TEXT", help="only runs whose name contains TEXT")
    parser.add_argument("--repeats", type=int, default=1,
                        help="runs with a topology change: repeat from perturbed starts, fracture statistics of each")
    parser.add_argument("--reference-spread", metavar="DIR", default=None,
                        help="folder of the reference's own repeated runs, DIR/NAME/<run>/frames.csv and summary.txt "
                             "(refDump outputs, e.g. from perturbed starts): our repeats are judged against their spread")
    parser.add_argument("--json", metavar="PATH", help="also write the result as JSON to PATH")


def main(args) -> int:
    import sys

    from csm_ros.solver.data.model import resolve_device

    from .provenance import run_header
    from .report import emit

    dev = resolve_device(args.device)
    r = run_conformance(profiles=args.profile or ["reference_2016"], device=dev, frames=args.frames, pattern=args.run,
                        repeats=max(1, args.repeats), precisions=args.precision or ["float32"],
                        spread=Path(args.reference_spread) if args.reference_spread else None)
    emit(run_header(sys.argv[1:], [dev]), conformance_text(r), r, args.json)
    return 0
