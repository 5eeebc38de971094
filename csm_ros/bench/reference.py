"""The reference scene files (../shared/reference/scenes), one line per scene.

By default the scenes behind published timings run (the dissertation's broken heart and
twisting bars, the I3D 2016 examples); ``--filter`` takes a glob on the path below
``inputFiles/`` (``'*'`` for every scene, ``'CubeComparisons/*'``, ``'convergenceTest_*'``).
A scene that does not load is listed with the reason and skipped.
"""

from __future__ import annotations

import fnmatch

from .scene_source import SceneUnavailable, load_bench_scene, reference_dir, reference_missing_message
from .speed import measure_speed

#: Scenes with published timings (dissertation and I3D 2016 paper), relative to inputFiles/.
PUBLISHED_SCENES = (
    "brokenHeart.json", "cubeTwistPlastic2.json", "cubeTwistPlasticFracture.json", "fracturingBall.json",
    "armadilloTorture.json", "swissCheese.json", "projectilePlateBrittleStrong.json",
)


def reference_files(pattern: str | None) -> list[str]:
    """Paths below inputFiles/ of the scenes matching `pattern` (None: `PUBLISHED_SCENES`)."""
    root = reference_dir()
    if root is None:
        return []
    base = root / "inputFiles"
    every = sorted(str(p.relative_to(base)) for p in base.rglob("*")
                   if p.is_file() and (p.suffix == ".json" or fnmatch.fnmatch(p.name, "convergenceTest_*.txt")))
    if pattern is None:
        return [p for p in PUBLISHED_SCENES if p in every]
    return [p for p in every if fnmatch.fnmatch(p, pattern) or fnmatch.fnmatch(p.rsplit("/", 1)[-1], pattern)]


def run_reference(device: str, *, steps: int, warmup: int, pattern: str | None, budget_s: float = 20.0) -> dict:
    root = reference_dir()
    if root is None:
        return {"available": False, "message": reference_missing_message(), "scenes": []}
    rows = []
    for rel in reference_files(pattern):
        name = "ref:" + rel
        try:
            scene, notes = load_bench_scene(name)
            r = measure_speed(scene, device, steps=steps, warmup=warmup, budget_s=budget_s, source=rel)
        except SceneUnavailable as exc:
            rows.append({"file": rel, "skipped": str(exc)})
            print(f"# {rel}: skipped ({exc})", flush=True)
            continue
        except (ValueError, RuntimeError) as exc:  # e.g. a clustering the solver cannot build
            rows.append({"file": rel, "skipped": f"{type(exc).__name__}: {exc}"})
            print(f"# {rel}: skipped ({type(exc).__name__}: {exc})", flush=True)
            continue
        r["file"] = rel
        r["notes"] = sorted(set(notes) | set(r["notes"]))
        rows.append(r)
        print(f"# {rel}: {r['step']['median_ms']:.3f} ms/step", flush=True)
    return {"available": True, "filter": pattern, "device": device, "scenes": rows}


def reference_text(r: dict) -> str:
    from .report import table

    if not r["available"]:
        return r["message"]
    if not r["scenes"]:
        return f"no reference scene matches {r['filter']!r}"
    rows, notes = [], []
    for x in r["scenes"]:
        if "skipped" in x:
            rows.append([x["file"], "-", "-", "-", "-", "-", "-", "skipped"])
            notes.append(f"{x['file']}: {x['skipped']}")
            continue
        s = x["step"]
        rows.append([x["file"], x["particles_before"], x["clusters_before"], s["median_ms"], s["p5_ms"], s["p95_ms"],
                     x["fractures_warmup"] + x["fractures_timed"], ",".join(x["stages"])])
        notes += [f"{x['file']}: {n}" for n in x["notes"]]
    out = table(["scene file", "particles", "clusters", "ms/step median", "p5", "p95", "fractures", "stages"], rows)
    return out + "".join(f"\nnote: {n}" for n in notes)
