"""Measure the round-off constant K of test_solver_physics.py's spinning-body bound on a device.

    PYTHONPATH=.:test python scripts/spin_roundoff.py --device cpu --runs 40
    CSM_CPU_BLOCKS=1 PYTHONPATH=.:test python scripts/spin_roundoff.py --device cpu --runs 40   # CUDA's order
    PYTHONPATH=.:test python scripts/spin_roundoff.py --device cuda:0 --runs 40

Runs the body `runs` times, one float32 ulp apart (`spin_drift`), and prints the relative L_z
drifts, their RMS, the worst, and K = RMS / σ_n(K = 1) (`spin_roundoff_sigma`): the constant to
compare with `SPIN_ROUNDOFF_K` of that device.
"""

import argparse
import math
import os

import numpy as np
import warp as wp

if os.environ.get("CSM_CPU_BLOCKS") == "1":
    wp.config.enable_cpu_blocks = True

from test_solver_physics import spin_drift, spin_roundoff_sigma  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--runs", type=int, default=40)
    ap.add_argument("--steps", type=int, default=3000)
    a = ap.parse_args()
    drifts = np.array([spin_drift(a.device, run, a.steps)[0] for run in range(a.runs)])
    rms = math.sqrt(np.mean(drifts ** 2))
    unit = spin_roundoff_sigma(a.device, a.steps, k=1.0)
    blocks = " (CPU blocks: CUDA's order of sums)" if os.environ.get("CSM_CPU_BLOCKS") == "1" else ""
    print(f"device {a.device}{blocks}, {a.runs} runs of {a.steps} steps")
    print(f"relative L_z drift: RMS {rms:.3g}, worst {np.abs(drifts).max():.3g}, mean {drifts.mean():.3g}")
    print(f"K = RMS / sigma(K=1) = {rms / unit:.3f} (sigma(K=1) = {unit:.3g})")


if __name__ == "__main__":
    main()
