"""Table of an ab_cpu.sh run: per scene, the thread CPU time per step of old and new (mean /
median / p99 / max ms, one entry per round), old/new of the means, the largest step over the
median per side and the kind of each side's largest step.

usage: python summarize_cpu.py OUTDIR ROUNDS SCENE..."""
import json
import sys


def load(path):
    return json.load(open(path))["result"]


def largest(r):
    k = max(range(len(r["cpu_ms"])), key=lambda i: r["cpu_ms"][i])
    return r["kinds"][k]


out, rounds, scenes = sys.argv[1], int(sys.argv[2]), sys.argv[3:]
print("| scene | old: mean / median / p99 / max per round | new: mean / median / p99 / max per round | old/new mean | max/median old -> new | largest step old; new |")
print("|---|---|---|---|---|---|")
for scene in scenes:
    name = scene.replace(":", "_")
    old = [load(f"{out}/{name}_r{r}_old.json") for r in range(1, rounds + 1)]
    new = [load(f"{out}/{name}_r{r}_new.json") for r in range(1, rounds + 1)]
    cell = lambda rs: "; ".join(f"{r['cpu']['mean_ms']:.2f} / {r['cpu']['median_ms']:.2f} / {r['cpu']['p99_ms']:.1f} / "
                                f"{r['cpu']['max_ms']:.1f}" for r in rs)
    ratio = ", ".join(f"{o['cpu']['mean_ms'] / n['cpu']['mean_ms']:.2f}" for o, n in zip(old, new))
    spike = lambda rs: ", ".join(f"{r['cpu']['max_ms'] / r['cpu']['median_ms']:.1f}" for r in rs)
    kinds = lambda rs: ", ".join(sorted(set(largest(r) for r in rs)))
    print(f"| {scene} | {cell(old)} | {cell(new)} | {ratio} | {spike(old)} -> {spike(new)} | {kinds(old)}; {kinds(new)} |")
