"""Per-step thread CPU of `step_cpu_time.py` outputs (ab_cpu.sh rounds), all steps and split
into steps with and without a fracture event: mean / median / p99 / max [ms].
usage: python summarize_steps.py DIR"""
import collections
import glob
import json
import sys

import numpy as np


def stats(a):
    if not len(a):
        return "-"
    return f"{a.mean():6.2f} {np.median(a):6.2f} {np.percentile(a, 99):6.2f} {a.max():6.2f} (n={len(a)})"


rows = collections.defaultdict(lambda: collections.defaultdict(list))
for f in sorted(glob.glob(sys.argv[1] + "/*.json")):
    j = json.load(open(f))["result"]
    side = f.rsplit("_", 1)[1][:-5]
    rows[j["scene"]][side].append((np.array(j["cpu_ms"]), np.array(["fracture" in k for k in j["kinds"]])))
for scene, sides in rows.items():
    print(f"{scene}  (mean median p99 max, ms)")
    for side in ("old", "new"):
        for r, (cpu, fr) in enumerate(sides.get(side, [])):
            q, f = cpu[~fr], cpu[fr]
            diff = f"{f.mean() - q.mean():6.2f}" if len(f) and len(q) else "     -"
            print(f"  {side} r{r + 1}: all {stats(cpu)} | no split {stats(q)} | split {stats(f)} | split - no split {diff}")
