"""Table of ab_threads.sh runs: per scene, thread count and tree, the medians over runs of each run's wall
mean / median / p99 / max and main-thread CPU median. usage: python summarize_ab.py OUTDIR"""
import glob, json, sys, collections
import numpy as np
d = sys.argv[1]
rows = collections.defaultdict(list)
for f in sorted(glob.glob(f"{d}/*.json")):
    j = json.load(open(f))["result"]
    name = f.rsplit("/", 1)[1][:-5]
    scene_t, r, side = name.rsplit("_", 2)
    rows[(scene_t, side)].append(j)
print("| scene | threads | tree | runs | wall mean | median | p99 | max (ms, median of runs) | main-thread CPU median | launch kinds |")
print("|---|---|---|---|---|---|---|---|---|---|")
for (st, side), js in sorted(rows.items()):
    scene, t = st.rsplit("_t", 1)
    w = {k: np.median([j["wall"][k] for j in js]) for k in ("mean_ms", "median_ms", "p99_ms", "max_ms")}
    c = np.median([j["cpu"]["median_ms"] for j in js])
    kinds = collections.Counter(k for j in js for k in j["kinds"])
    print(f"| {scene} | {t} | {side} | {len(js)} | {w['mean_ms']:.2f} | {w['median_ms']:.2f} | {w['p99_ms']:.2f} | {w['max_ms']:.2f} | {c:.2f} | {dict(kinds)} |")
