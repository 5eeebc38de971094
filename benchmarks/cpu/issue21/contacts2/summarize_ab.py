"""Summarise ab.sh output: per scene and round, old/new ms per step (mean, median, p99, max,
min), the largest step over the median, the profiled collision stage, and old/new ratios.

usage: python summarize_ab.py OUTDIR ROUNDS
"""
import json
import sys
from pathlib import Path

SCENES = ("broken_heart", "projectile_plate_brittle", "fracturing_ball", "twisting_bar_fracture", "pile")
out, rounds = Path(sys.argv[1]), int(sys.argv[2])
print("| scene | round | side | commit | mean | median | p99 | max | min | max / median | collisions (profiled median) | clusters after |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|")
ratios = {}
for scene in SCENES:
    for r in range(1, rounds + 1):
        row = {}
        for side in ("old", "new"):
            path = out / f"{scene}_r{r}_{side}.json"
            if not path.exists():
                continue
            d = json.loads(path.read_text())
            s, res = d["result"]["step"], d["result"]
            coll = res.get("profile", {}).get("stage_median_ms", {}).get("collisions", float("nan"))
            row[side] = s
            print(f"| {scene} | {r} | {side} | {d['header']['commit'][:7]} | {s['mean_ms']:.2f} | {s['median_ms']:.2f} "
                  f"| {s['p99_ms']:.2f} | {s['max_ms']:.2f} | {s['min_ms']:.2f} | {s['max_ms'] / s['median_ms']:.1f} "
                  f"| {coll:.2f} | {res['clusters_after']} |")
        if len(row) == 2:
            ratios.setdefault(scene, []).append((row["old"]["mean_ms"] / row["new"]["mean_ms"],
                                                 row["old"]["median_ms"] / row["new"]["median_ms"],
                                                 row["old"]["min_ms"] / row["new"]["min_ms"]))
print()
print("| scene | old/new mean | old/new median | old/new min |")
print("|---|---|---|---|")
for scene, rs in ratios.items():
    print(f"| {scene} | " + " | ".join(", ".join(f"{x[k]:.2f}" for x in rs) for k in range(3)) + " |")
