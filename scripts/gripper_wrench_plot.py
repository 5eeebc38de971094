"""Record the gripper demo's finger wrenches and plot them (docs/gripper_wrench.png).

    python scripts/gripper_wrench_plot.py [--csv docs/gripper_wrench.csv] [--png docs/gripper_wrench.png]
    python scripts/gripper_wrench_plot.py --plot-only --csv recorded.csv

Runs the bundled `gripper` scene on the CPU with the script `csm_gripper` publishes
(`csm_ros.demo.gripper.finger_poses`, samples `LEAD` ahead, as the node receives them), records
per step the force on each finger (world frame: what `<finger>/wrench` carries, which is in
the finger's frame, identical here because the fingers do not turn), the particles they hold
and the fragment count into a CSV, then plots the pulling force (x) and the weight carried (y)
of both fingers together against simulated time, with the tear marked.
"""

from __future__ import annotations

import argparse
import csv

import numpy as np

COLUMNS = ["time_s", "left_fx", "left_fy", "left_fz", "right_fx", "right_fy", "right_fz", "held", "fragments"]


def record(path: str) -> None:
    from csm_ros.demo.gripper import LEAD, duration, finger_poses
    from csm_ros.scenes import load_scene
    from csm_ros.solver import Simulation, scene_params

    scene = load_scene("gripper")
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": "cpu"}))
    fingers = {n: sim.control.get(n) for n in ("finger_left", "finger_right")}
    rows = []
    while sim.time < duration() - 1e-9:
        ahead = sim.time + LEAD
        positions, _ = finger_poses(ahead)
        for name, c in fingers.items():
            c.accept_pose(positions[name], (0.0, 0.0, 0.0, 1.0), ahead)
            c.set_grasp(finger_poses(sim.time)[1])
        sim.step()
        w = sim.solver.collider_stage.wrenches()
        left, right = w["finger_left"], w["finger_right"]
        rows.append([sim.time, *left.force, *right.force, left.held + right.held, sim.solver.fragment_count])
    with open(path, "w", newline="", encoding="utf-8") as f:
        out = csv.writer(f)
        out.writerow(COLUMNS)
        out.writerows([[f"{v:.6g}" for v in r] for r in rows])


def plot(csv_path: str, png_path: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    data = np.genfromtxt(csv_path, delimiter=",", names=True)
    t = data["time_s"]
    pull = data["left_fx"] + data["right_fx"]
    carry = -(data["left_fy"] + data["right_fy"])
    squeeze = 0.5 * (data["left_fz"] - data["right_fz"])
    fig, ax = plt.subplots(figsize=(8, 3.6), dpi=110)
    ax.plot(t, squeeze, label="squeeze (z, mean of the fingers)", color="tab:green")
    ax.plot(t, pull, label="pull along the bar (x, both fingers)", color="tab:blue")
    ax.plot(t, carry, label="weight carried (-y, both fingers)", color="tab:orange")
    frags = data["fragments"]
    grasped = data["held"] > 0
    if grasped.any():
        first = int(np.argmax(grasped))
        torn = np.flatnonzero(frags[first:] > frags[first]) + first
        if len(torn):
            ax.axvline(t[torn[0]], color="tab:red", linestyle="--", label=f"bar torn (t = {t[torn[0]]:.2f} s)")
    ax.set_xlabel("simulated time [s]")
    ax.set_ylabel("force on the fingers [N]")
    ax.set_title("gripper scene: finger wrenches (squeeze the ball, grasp and tear the bar)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="upper left")
    fig.tight_layout()
    fig.savefig(png_path)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", default="docs/gripper_wrench.csv")
    ap.add_argument("--png", default="docs/gripper_wrench.png")
    ap.add_argument("--plot-only", action="store_true", help="plot an existing CSV")
    args = ap.parse_args()
    if not args.plot_only:
        record(args.csv)
    plot(args.csv, args.png)


if __name__ == "__main__":
    main()
