"""Table of an ab.sh run: per scene, old and new per round (mean / median / p99 / max ms per
step), old/new of the means, the largest step over the median per side, and what kind of step
the largest one of each side was (`step_by_kind`: graph, graph+fracture, capture...).

usage: python summarize_ab.py OUTDIR ROUNDS SCENE..."""
import json
import sys


def load(path):
    return json.load(open(path))["result"]


def worst_kind(r):
    kinds = r["step_by_kind"]
    return max(kinds, key=lambda k: kinds[k]["max_ms"])


out, rounds, scenes = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
print("| scene | old mean / median / p99 / max (rounds) | new mean / median / p99 / max (rounds) | old/new mean | max/median old -> new | largest step, old; new |")
print("|---|---|---|---|---|---|")
for scene in scenes:
    name = scene.replace(":", "_")
    old = [load(f"{out}/{name}_r{r}_old.json") for r in range(1, rounds + 1)]
    new = [load(f"{out}/{name}_r{r}_new.json") for r in range(1, rounds + 1)]
    cell = lambda rs: "; ".join(f"{r['step']['mean_ms']:.2f} / {r['step']['median_ms']:.2f} / {r['step']['p99_ms']:.1f} / "
                                f"{r['step']['max_ms']:.1f}" for r in rs)
    ratio = ", ".join(f"{o['step']['mean_ms'] / n['step']['mean_ms']:.2f}" for o, n in zip(old, new))
    spike = lambda rs: ", ".join(f"{r['step']['max_ms'] / r['step']['median_ms']:.1f}" for r in rs)
    kinds = lambda rs: ", ".join(worst_kind(r) for r in rs)
    print(f"| {scene} | {cell(old)} | {cell(new)} | {ratio} | {spike(old)} -> {spike(new)} | {kinds(old)}; {kinds(new)} |")
