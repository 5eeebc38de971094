"""``csm_bench accuracy``: speed against error of the solver settings, and physical checks.

For one scene (or several), a converged reference run (``solver.substeps`` x16 at the same
published ``solver.dt``, so every published step is a matched time, x4
``solver.constraint_iterations``, in float64) is compared with a sweep over substeps and
constraint iterations in float32 and over substeps in float64 (at the scene's own iterations):

* error: RMS particle distance to the reference at the matched published steps, relative to
  the diagonal of the scene's initial bounding box, up to the first fracture of either run
  (a topology change renumbers particles, so correspondence ends there);
* fracture statistics over the whole run: time of the first fracture, number of fracture
  events, fragments at the end, each next to the reference's;
* speed: wall milliseconds per simulated second on the same device, every step timed between
  device synchronisations (`timing.synchronize`), in the same process as the reference.

Precision: ``solver.precision`` float32 (the default) or float64 (the same kernels built in
double, `csm_ros.solver.data.precision`), for every scene, fracture included. The reference is float64
so that the float32 rows' error includes their round-off; the float64 rows show where the error
is discretisation and where it is round-off.

``--physics`` runs the physical checks on small bodies built in code instead: linear and
angular momentum drift in free flight, rigid-rotation error at stiffness 1, elastic recovery
from ``initial_stretch``, kinetic energy over a long undamped elastic run.

``run_accuracy(scene)`` and ``run_physics()`` return dicts; ``main`` prints tables, writes
``--json``, ``--plot`` (Pareto PNG) and ``--markdown``.
"""

from __future__ import annotations

import argparse
import math
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .timing import summarize, synchronize

#: Scenes of the published accuracy table and the simulated duration of each [s]: up to a
#: little after the first fracture of the scene's own setting (broken heart ~1.05 s, ball
#: ~0.72 s, brittle plate ~0.37 s); the twisting bar does not fracture (2 s of its 10 s twist).
DEFAULT_SCENES = {
    "broken_heart": 1.5,
    "twisting_bar": 2.0,
    "fracturing_ball": 1.0,
    "projectile_plate_brittle": 0.6,
}
DEFAULT_SUBSTEPS = (1, 2, 4, 8)
DEFAULT_ITERATIONS = (1, 2, 4, 8)
#: The reference: substeps x16 and constraint iterations x4 of the scene's own setting.
REFERENCE_SUBSTEP_FACTOR = 16
REFERENCE_ITERATION_FACTOR = 4
#: A setting "agrees" with the reference when its RMS error is at most this fraction of the
#: bounding-box diagonal (the rule the recommended default is picked by).
DEFAULT_TOLERANCE = 0.01


@dataclass(frozen=True)
class Setting:
    """One point of the sweep.

    Attributes:
        substeps: ``solver.substeps`` (the substep length is ``solver.dt / substeps``).
        iterations: ``solver.constraint_iterations``.
        precision: ``solver.precision``, ``"float32"`` or ``"float64"``.
    """

    substeps: int
    iterations: int
    precision: str = "float32"

    @property
    def label(self) -> str:
        return f"s{self.substeps} i{self.iterations}" + ("" if self.precision == "float32" else " f64")

    def overrides(self) -> dict:
        return {"solver.substeps": int(self.substeps), "solver.constraint_iterations": int(self.iterations),
                "solver.precision": self.precision}


# -------------------------------------------------------------------------------------------------
# scenes and runs


def _load(scene):
    """(SceneSpec, name, load notes) from a SceneSpec or a bench scene name."""
    if isinstance(scene, str):
        from .scene_source import load_bench_scene

        spec, notes = load_bench_scene(scene)
        return spec, scene, notes
    return scene, scene.name, []


def _params(scene, device: str, setting: Setting | None = None):
    from csm_ros.solver import scene_params

    overrides = {"solver.device": device}
    if setting is not None:
        overrides.update(setting.overrides())
    return scene_params(scene, overrides=overrides)


def scene_setting(scene) -> Setting:
    """The scene's own (default) substeps and constraint iterations."""
    p = _params(scene, "cpu")
    return Setting(int(p.solver_substeps), int(p.solver_constraint_iterations))


def reference_setting(own: Setting) -> Setting:
    """Substeps x16 (capped at the parameter's maximum, 64 x16 would exceed it) and iterations x4,
    in float64."""
    from csm_ros.spec.params import SPEC_BY_NAME

    top_s = int(SPEC_BY_NAME["solver.substeps"].high)
    top_i = int(SPEC_BY_NAME["solver.constraint_iterations"].high)
    return Setting(min(top_s, own.substeps * REFERENCE_SUBSTEP_FACTOR),
                   min(top_i, own.iterations * REFERENCE_ITERATION_FACTOR), "float64")


def bbox_diagonal(x: np.ndarray) -> float:
    """Diagonal of the axis-aligned bounding box of points x [n, 3] [m]."""
    return float(np.linalg.norm(x.max(0) - x.min(0))) if len(x) else 0.0


def _make_sim(scene, device: str, setting: Setting):
    from csm_ros.solver import Simulation

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        return Simulation(scene, _params(scene, device, setting))


def run_setting(scene, setting: Setting, *, device: str, steps: int, reference: dict | None = None,
                record_every: int = 1, keep_positions: bool = False) -> dict:
    """Run `scene` at `setting` for `steps` published steps.

    Every step is timed between device synchronisations. Positions are compared (or, with
    `keep_positions`, stored) at every `record_every`-th published step until the run's first
    fracture. With `reference` (a result of this function with ``keep_positions``), the error
    against it is returned as well (see `position_error`).
    """
    sim = _make_sim(scene, device, setting)
    dt = float(sim.params.solver_dt)
    x0 = sim.positions().astype(np.float64)
    diag = reference["diagonal_m"] if reference else bbox_diagonal(x0)
    kept: dict[int, np.ndarray] = {}
    sq_errors: dict[int, float] = {}
    step_ms: list[float] = []
    first_fracture = None
    fractures = 0
    finite = True
    report = None
    for _ in range(int(steps)):
        synchronize(device)
        t = time.perf_counter()
        report = sim.step()
        synchronize(device)
        step_ms.append(1e3 * (time.perf_counter() - t))
        if report.fractures:
            fractures += len(report.fractures)
            if first_fracture is None:
                first_fracture = (report.step, report.time)
        if first_fracture is None and report.step % record_every == 0:
            x = sim.positions().astype(np.float64)
            if keep_positions:
                kept[report.step] = x
            if reference is not None and report.step in reference["positions"]:
                d = x - reference["positions"][report.step]
                sq_errors[report.step] = float(np.mean(np.sum(d * d, axis=1)))
    x_end = sim.positions()
    finite = bool(np.isfinite(x_end).all())
    simulated_s = len(step_ms) * dt
    out = {
        "setting": setting.label,
        "substeps": setting.substeps,
        "iterations": setting.iterations,
        "precision": setting.precision,
        "steps": len(step_ms),
        "dt_s": dt,
        "simulated_s": simulated_s,
        "wall_ms": float(sum(step_ms)),
        "ms_per_simulated_s": float(sum(step_ms)) / simulated_s if simulated_s else math.nan,
        "step_ms": summarize(step_ms),
        "first_fracture_step": first_fracture[0] if first_fracture else None,
        "first_fracture_s": first_fracture[1] if first_fracture else None,
        "fractures": fractures,
        "fragments_end": int(report.fragment_count) if report is not None else 1,
        "particles_end": int(sim.particle_count),
        "finite": finite,
        "diagonal_m": diag,
    }
    if keep_positions:
        out["positions"] = kept
    if reference is not None:
        out.update(position_error(sq_errors, reference, out, diag))
    return out


def position_error(sq_errors: dict[int, float], reference: dict, run: dict, diag: float) -> dict:
    """Error summary from per-step mean squared distances [m^2] at matched steps.

    Matched steps are those both runs recorded before either one's first fracture.
    ``error_rms``: sqrt of the mean over matched steps and particles, / diagonal;
    ``error_max``: the largest per-step RMS, / diagonal; ``error_final``: at the last matched
    step; ``matched_steps`` and ``window_s`` (simulated time up to the last matched step).
    """
    stop = min([s for s in (reference.get("first_fracture_step"), run.get("first_fracture_step")) if s]
               or [math.inf])
    steps = sorted(s for s in sq_errors if s < stop)
    if not steps or diag <= 0.0:
        nan = math.nan
        return {"error_rms": nan, "error_max": nan, "error_final": nan, "matched_steps": 0, "window_s": 0.0}
    e = np.array([sq_errors[s] for s in steps])
    return {
        "error_rms": float(math.sqrt(e.mean()) / diag),
        "error_max": float(math.sqrt(e.max()) / diag),
        "error_final": float(math.sqrt(e[-1]) / diag),
        "matched_steps": len(steps),
        "window_s": steps[-1] * run["dt_s"],
    }


def pareto_front(points: list[tuple[float, float]]) -> list[int]:
    """Indices of the points (cost, error) not dominated by another (lower or equal in both,
    lower in one). NaN points are never on the front."""
    idx = []
    for i, (c, e) in enumerate(points):
        if not (math.isfinite(c) and math.isfinite(e)):
            continue
        dominated = any(math.isfinite(c2) and math.isfinite(e2) and c2 <= c and e2 <= e and (c2 < c or e2 < e)
                        for j, (c2, e2) in enumerate(points) if j != i)
        if not dominated:
            idx.append(i)
    return sorted(idx, key=lambda i: points[i][0])


def run_accuracy(scene, *, device: str = "cpu", duration: float | None = None,
                 substeps=DEFAULT_SUBSTEPS, iterations=DEFAULT_ITERATIONS, record_every: int = 1,
                 float64: bool = True, tolerance: float = DEFAULT_TOLERANCE, warmup: bool = True,
                 timing_repeats: int = 2, log=print) -> dict:
    """Reference run and sweep (with `float64`: also float64 at every substep count) of one
    scene; see the module doc.

    `scene`: a bench scene name or a `SceneSpec`. `duration` [s]: simulated time of every run
    (default: `DEFAULT_SCENES` or 1 s). Returns a dict with ``reference``, ``runs`` (the sweep,
    each with errors and ``pareto``, float32 and float64 rows alike), the scene's own setting and the recommended one. Every sweep setting is run `timing_repeats`
    times (later passes in reverse order, timing only) and its speed is the fastest pass, so a
    burst of load on a shared machine does not move a point; the reference is timed once.
    """
    spec, name, notes = _load(scene)
    from csm_ros.solver.data.model import resolve_device

    device = resolve_device(device)
    duration = float(duration if duration is not None else DEFAULT_SCENES.get(name, 1.0))
    dt = float(_params(spec, device).solver_dt)
    steps = max(1, int(round(duration / dt)))
    own = scene_setting(spec)
    ref_setting = reference_setting(own)
    grid = [Setting(s, i) for s in substeps for i in iterations]
    if own not in grid:
        grid.append(own)
    if float64:
        grid += [Setting(s, own.iterations, "float64") for s in substeps]
    t_start = time.perf_counter()
    if warmup:  # load / compile every kernel module the runs use, untimed
        run_setting(spec, Setting(1, 1), device=device, steps=steps)
    ref = run_setting(spec, ref_setting, device=device, steps=steps, record_every=record_every, keep_positions=True)
    ref.update(error_rms=0.0, error_max=0.0, error_final=0.0, matched_steps=len(ref["positions"]),
               window_s=max(ref["positions"], default=0) * dt)
    log(f"# {name}: reference {ref_setting.label}: {ref['ms_per_simulated_s']:.0f} ms/sim-s, "
        f"first fracture {ref['first_fracture_s']}", flush=True)
    runs = []
    for s in grid:
        r = run_setting(spec, s, device=device, steps=steps, reference=ref, record_every=record_every)
        runs.append(r)
        log(f"# {name}: {s.label}: error {r['error_rms']:.3g} over {r['matched_steps']} steps, "
            f"{r['ms_per_simulated_s']:.0f} ms/sim-s", flush=True)
    for rep in range(1, int(timing_repeats)):
        order = list(range(len(grid)))[::-1 if rep % 2 else 1]
        for i in order:
            t = run_setting(spec, grid[i], device=device, steps=steps)
            runs[i].setdefault("ms_per_simulated_s_passes", [runs[i]["ms_per_simulated_s"]])
            runs[i]["ms_per_simulated_s_passes"].append(t["ms_per_simulated_s"])
        log(f"# {name}: timing pass {rep + 1} done", flush=True)
    for r in runs:
        if "ms_per_simulated_s_passes" in r:
            r["ms_per_simulated_s"] = min(r["ms_per_simulated_s_passes"])
    front = pareto_front([(r["ms_per_simulated_s"], r["error_rms"]) for r in runs])
    for i, r in enumerate(runs):
        r["pareto"] = i in front
        r["own"] = (r["substeps"], r["iterations"], r["precision"]) == (own.substeps, own.iterations, own.precision)
    for r in runs:
        r.pop("positions", None)
    positions = ref.pop("positions")
    ref["recorded_steps"] = len(positions)
    recommended = recommend(runs, tolerance)
    return {
        "scene": name, "device": device, "duration_s": steps * dt, "steps": steps, "dt_s": dt,
        "record_every": record_every, "particles": int(ref["particles_end"]) if not ref["fractures"] else None,
        "diagonal_m": ref["diagonal_m"], "own_setting": own.label, "reference_setting": ref_setting.label,
        "reference": ref, "runs": runs,
        "tolerance": tolerance, "recommended": recommended, "load_notes": notes, "timing_repeats": int(timing_repeats),
        "bench_wall_s": time.perf_counter() - t_start,
    }


def recommend(runs: list[dict], tolerance: float) -> dict:
    """The cheapest Pareto setting with ``error_rms <= tolerance``; else the most accurate one."""
    front = [r for r in runs if r.get("pareto")]
    ok = [r for r in front if r["error_rms"] <= tolerance]
    if ok:
        best = min(ok, key=lambda r: r["ms_per_simulated_s"])
        why = f"cheapest Pareto setting with RMS error <= {tolerance:g} of the diagonal"
    elif front:
        best = min(front, key=lambda r: r["error_rms"])
        why = f"no setting within {tolerance:g} of the diagonal; the most accurate Pareto setting"
    else:
        return {"setting": None, "reason": "no finite result"}
    return {"setting": best["setting"], "substeps": best["substeps"], "iterations": best["iterations"],
            "error_rms": best["error_rms"], "ms_per_simulated_s": best["ms_per_simulated_s"], "reason": why}


# -------------------------------------------------------------------------------------------------
# output


COLUMNS = ["setting", "prec", "error rms", "error max", "matched s", "ms/sim-s", "1st fracture s",
           "fractures", "fragments", "front"]


def _row(r: dict) -> list:
    def cell(key):
        v = r.get(key)
        return "-" if v is None else (f"{v:.3f}" if isinstance(v, float) else str(v))

    def err(key):
        v = r.get(key)
        return "-" if v is None or not math.isfinite(v) else ("0" if v == 0 else f"{v:.3g}")

    mark = ("*" if r.get("pareto") else "") + (" own" if r.get("own") else "")
    return [r["setting"], r["precision"], err("error_rms"), err("error_max"), f"{r['window_s']:.3f}",
            f"{r['ms_per_simulated_s']:.0f}",
            cell("first_fracture_s"), cell("fractures"), cell("fragments_end"), mark.strip() or ""]


def accuracy_rows(result: dict) -> list[list]:
    ref = result["reference"]
    rows = [_row(dict(ref, setting=ref["setting"] + " (ref)"))]
    rows += [_row(r) for r in result["runs"]]
    return rows


def accuracy_text(result: dict) -> str:
    from .report import table

    r = result
    lines = [f"scene {r['scene']}: {r['steps']} steps of {r['dt_s']:.4g} s ({r['duration_s']:.3g} s simulated), "
             f"bounding-box diagonal {r['diagonal_m']:.3g} m; own setting {r['own_setting']}, "
             f"reference {r['reference_setting']}",
             table(COLUMNS, accuracy_rows(r)),
             "errors relative to the diagonal, at matched steps before the first fracture of either run; "
             "* = Pareto front (error vs ms per simulated second)"]
    rec = r["recommended"]
    lines.append(f"recommended: {rec['setting']} ({rec['reason']})")
    return "\n".join(lines)


def accuracy_markdown(result: dict) -> str:
    from .report import fmt

    cols = COLUMNS
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for row in accuracy_rows(result):
        lines.append("| " + " | ".join(fmt(c) if not isinstance(c, str) else c for c in row) + " |")
    return "\n".join(lines)


def plot_accuracy(result: dict, path: str) -> None:
    """Log-log scatter of error against ms per simulated second, the Pareto front as a line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    every = [r for r in result["runs"] if math.isfinite(r["error_rms"]) and r["error_rms"] > 0]
    runs = [r for r in every if r["precision"] == "float32"]
    fig, ax = plt.subplots(figsize=(6.4, 4.6), dpi=120)
    iters = sorted({r["iterations"] for r in runs})
    markers = dict(zip(iters, "os^Dv<>p"))
    for s in sorted({r["substeps"] for r in runs}):
        sel = [r for r in runs if r["substeps"] == s]
        for r in sel:
            ax.scatter(r["ms_per_simulated_s"], r["error_rms"], marker=markers[r["iterations"]], s=36,
                       color=f"C{int(math.log2(s)) % 10}", zorder=3,
                       edgecolors="k" if r.get("pareto") else "none")
        ax.plot([], [], "o", color=f"C{int(math.log2(s)) % 10}", label=f"{s} substep{'s' if s > 1 else ''}")
    for i in iters:
        ax.plot([], [], markers[i], color="gray", label=f"{i} iteration{'s' if i > 1 else ''}")
    doubles = sorted((r for r in every if r["precision"] == "float64"), key=lambda r: r["substeps"])
    for r in doubles:
        ax.scatter(r["ms_per_simulated_s"], r["error_rms"], marker="x", s=40, zorder=3,
                   color=f"C{int(math.log2(r['substeps'])) % 10}")
    if doubles:
        ax.plot([], [], "x", color="gray", label=f"float64, {doubles[0]['iterations']} iterations")
    front = sorted((r for r in every if r.get("pareto")), key=lambda r: r["ms_per_simulated_s"])
    if front:
        ax.plot([r["ms_per_simulated_s"] for r in front], [r["error_rms"] for r in front], "-", color="k",
                lw=1.2, zorder=2, label="Pareto front")
    for r in runs:
        if r.get("own") or r.get("pareto"):
            ax.annotate(r["setting"] + (" (own)" if r.get("own") else ""), (r["ms_per_simulated_s"], r["error_rms"]),
                        fontsize=7, xytext=(4, 3), textcoords="offset points")
    ref = result["reference"]
    ax.axvline(ref["ms_per_simulated_s"], color="gray", ls=":", lw=1,
               label=f"reference {ref['setting']} (error 0)")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(f"ms wall time per simulated second ({result['device']})")
    ax.set_ylabel("RMS position error / bounding-box diagonal")
    ax.set_title(f"{result['scene']}: error against the {ref['setting']} reference up to the first fracture",
                 fontsize=9)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)


# -------------------------------------------------------------------------------------------------
# physical checks


def _box_sim(device: str, size, spacing: float, n_clusters: int, radius: float, *, initial_stretch=(1, 1, 1),
             seed: int = 0, **overrides):
    from csm_ros.spec.scene import SceneSpec

    from .stability import box_body, make_sim

    body = box_body(size=size, spacing=spacing, n_clusters=n_clusters, radius=radius, jitter=0.1)
    scene = SceneSpec("physics_box", [body], initial_stretch=tuple(float(s) for s in initial_stretch))
    return make_sim(scene, device, **{"solver.gravity": (0.0, 0.0, 0.0), **overrides})


def _momenta(sim, m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Linear momentum [kg m/s] and angular momentum about the centre of mass [kg m^2/s]."""
    x, v = sim.positions().astype(np.float64), sim.velocities().astype(np.float64)
    c = (m[:, None] * x).sum(0) / m.sum()
    return m @ v, (m[:, None] * np.cross(x - c, v)).sum(0)


def rigid_fit_error(x: np.ndarray, rest: np.ndarray, masses: np.ndarray) -> float:
    """Mass-weighted RMS distance of x to the best rigid fit of the rest shape, / its diagonal."""
    w = masses / masses.sum()
    cx, cr = w @ x, w @ rest
    h = ((rest - cr) * w[:, None]).T @ (x - cx)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    fit = (rest - cr) @ r.T + cx
    return float(np.sqrt((w * ((x - fit) ** 2).sum(1)).sum()) / bbox_diagonal(rest))


def check_free_flight(device: str = "cpu", steps: int = 600, max_stretch: float = 10.0) -> dict:
    """Momentum drift of a deformed, spinning and translating body: no gravity, no planes, no
    damping. With a small `max_stretch` strain limiting binds; with 10 it never does."""
    from .stability import host_masses, set_state

    sim = _box_sim(device, (0.6, 0.2, 0.2), 0.05, 6, 0.2, **{"material.stiffness": 0.5, "material.damping": 0.0,
                                                            "material.max_stretch": max_stretch})
    rng = np.random.default_rng(3)
    x0 = sim.positions().astype(np.float64)
    c0 = x0.mean(0)
    x = c0 + (x0 - c0) @ (np.eye(3) + 0.05 * rng.standard_normal((3, 3))).T
    v = np.array([1.0, -2.0, 0.5]) + np.cross([0.5, 1.0, 0.2], x - c0)
    set_state(sim, positions=x, velocities=v)
    m = host_masses(sim)
    p0, l0 = _momenta(sim, m)
    worst_p = worst_l = 0.0
    for k in range(int(steps)):
        sim.step()
        if k % 10 == 9 or k == steps - 1:
            p, l = _momenta(sim, m)
            worst_p = max(worst_p, float(np.linalg.norm(p - p0) / np.linalg.norm(p0)))
            worst_l = max(worst_l, float(np.linalg.norm(l - l0) / np.linalg.norm(l0)))
    p1, l1 = _momenta(sim, m)
    limited = max_stretch < 1.0
    return {"name": "free_flight_strain_limited" if limited else "free_flight", "steps": int(steps),
            "particles": sim.particle_count, "max_stretch": max_stretch,
            "linear_drift_rel": float(np.linalg.norm(p1 - p0) / np.linalg.norm(p0)),
            "linear_drift_rel_max": worst_p,
            "angular_drift_rel": float(np.linalg.norm(l1 - l0) / np.linalg.norm(l0)),
            "angular_drift_rel_max": worst_l,
            "description": "deformed 5 % at random, translating at 2.3 m/s, spinning at 1.1 rad/s; stiffness 0.5, "
                           f"no damping, max stretch {max_stretch:g}"
                           + (" (strain limiting binds)" if limited else " (strain limiting never binds)")
                           + ", no gravity or planes"}


def check_rigid_rotation(device: str = "cpu", steps: int = 1000, omega=(0.1, 0.25, 0.05), substeps: int = 2) -> dict:
    """Shape error of a body spinning freely at stiffness 1 (rigid-fit RMS / diagonal) and how
    much of its angular momentum it keeps."""
    from .stability import host_masses, rest_positions, set_state

    sim = _box_sim(device, (0.6, 0.2, 0.2), 0.05, 6, 0.2, **{"material.stiffness": 1.0, "material.damping": 0.0,
                                                            "solver.substeps": substeps})
    rest = rest_positions(sim)
    m = host_masses(sim)
    x = sim.positions().astype(np.float64)
    c = (m[:, None] * x).sum(0) / m.sum()
    set_state(sim, velocities=np.cross(np.asarray(omega, np.float64), x - c))
    _, l0 = _momenta(sim, m)
    worst = 0.0
    for k in range(int(steps)):
        sim.step()
        if k % 25 == 24 or k == steps - 1:
            worst = max(worst, rigid_fit_error(sim.positions().astype(np.float64), rest, m))
    _, l1 = _momenta(sim, m)
    return {"name": "rigid_rotation", "steps": int(steps), "particles": sim.particle_count, "substeps": substeps,
            "omega_rad_s": list(map(float, omega)), "shape_error_max": worst,
            "shape_error_final": rigid_fit_error(sim.positions().astype(np.float64), rest, m),
            "angular_drift_rel": float(np.linalg.norm(l1 - l0) / np.linalg.norm(l0)),
            "description": "free spin at stiffness 1, no damping; error = RMS distance to the best rigid fit"}


def check_elastic_recovery(device: str = "cpu", steps: int = 300, stretch=(1.25, 0.85, 1.0)) -> dict:
    """Residual shape error after a body released from ``initial_stretch`` (damped, elastic)."""
    from .stability import host_masses, rest_positions

    sim = _box_sim(device, (0.6, 0.2, 0.2), 0.05, 6, 0.2, initial_stretch=stretch,
                   **{"material.stiffness": 0.5, "material.damping": 0.2, "material.max_stretch": 10.0})
    rest, m = rest_positions(sim), host_masses(sim)
    e0 = rigid_fit_error(sim.positions().astype(np.float64), rest, m)
    history = []
    for k in range(int(steps)):
        sim.step()
        if k % 50 == 49:
            history.append(rigid_fit_error(sim.positions().astype(np.float64), rest, m))
    e1 = rigid_fit_error(sim.positions().astype(np.float64), rest, m)
    return {"name": "elastic_recovery", "steps": int(steps), "particles": sim.particle_count,
            "initial_stretch": list(map(float, stretch)), "shape_error_start": e0, "shape_error_end": e1,
            "shape_error_every_50_steps": history,
            "description": "released from initial_stretch; stiffness 0.5, damping 0.2, no strain limit; "
                           "error = RMS distance to the best rigid fit of the rest shape / diagonal"}


def check_long_energy(device: str = "cpu", steps: int = 10_000, sample_every: int = 10) -> dict:
    """Kinetic energy of a small undamped elastic body, deformed and spinning, over a long run."""
    from .stability import host_masses, kinetic_energy, set_state

    sim = _box_sim(device, (0.3, 0.1, 0.1), 0.05, 4, 0.15, **{"material.stiffness": 0.5, "material.damping": 0.0})
    x0 = sim.positions().astype(np.float64)
    c0 = x0.mean(0)
    x = c0 + (x0 - c0) * np.array([1.1, 0.95, 1.0])
    set_state(sim, positions=x, velocities=np.cross([0.0, 0.0, 1.0], x - c0))
    m = host_masses(sim)
    p0, l0 = _momenta(sim, m)
    e = []
    for k in range(int(steps)):
        sim.step()
        if k % sample_every == 0:
            e.append(kinetic_energy(sim))
    e = np.asarray(e)
    p1, l1 = _momenta(sim, m)
    n = max(1, len(e) // 10)
    e_first, e_last = float(e[:n].mean()), float(e[-n:].mean())
    peak_first, peak_last = float(e[:n].max()), float(e[-n:].max())
    return {"name": "long_elastic_energy", "steps": int(steps), "particles": sim.particle_count,
            "kinetic_first_tenth_mean_J": e_first, "kinetic_last_tenth_mean_J": e_last,
            "kinetic_max_J": float(e.max()), "kinetic_min_J": float(e.min()),
            "last_over_first": e_last / e_first if e_first > 0 else math.nan,
            "peak_last_over_peak_first": peak_last / peak_first if peak_first > 0 else math.nan,
            "max_over_first": float(e.max()) / e_first if e_first > 0 else math.nan,
            "finite": bool(np.isfinite(e).all() and np.isfinite(sim.positions()).all()),
            "linear_drift_abs": float(np.linalg.norm(p1 - p0)),
            "angular_drift_rel": float(np.linalg.norm(l1 - l0) / np.linalg.norm(l0)),
            "description": "63 particles, 4 clusters, stretched 10 % and spinning at 1 rad/s; stiffness 0.5, "
                           "no damping, no gravity; kinetic energy sampled every 10 steps"}


def run_physics(device: str = "cpu", *, scale: float = 1.0) -> dict:
    """All physical checks; `scale` multiplies every step count (tests use a small one)."""
    from csm_ros.solver.data.model import resolve_device

    device = resolve_device(device)
    n = lambda k: max(10, int(round(k * scale)))  # noqa: E731
    checks = []
    for fn, steps, kw in ((check_free_flight, 600, {}), (check_free_flight, 600, {"max_stretch": 0.02}),
                          (check_rigid_rotation, 1000, {}), (check_elastic_recovery, 300, {}),
                          (check_long_energy, 10_000, {})):
        t = time.perf_counter()
        r = fn(device, steps=n(steps), **kw)
        r["wall_s"] = time.perf_counter() - t
        checks.append(r)
    return {"device": device, "checks": checks}


def physics_text(result: dict) -> str:
    from .report import fmt, table

    rows = []
    for c in result["checks"]:
        if c["name"].startswith("free_flight"):
            value = (f"linear drift {fmt(c['linear_drift_rel_max'])} rel (max), "
                     f"angular drift {fmt(c['angular_drift_rel_max'])} rel (max)")
        elif c["name"] == "rigid_rotation":
            value = (f"shape error max {fmt(c['shape_error_max'])} of diag, "
                     f"angular momentum drift {fmt(c['angular_drift_rel'])} rel")
        elif c["name"] == "elastic_recovery":
            value = f"shape error {fmt(c['shape_error_start'])} -> {fmt(c['shape_error_end'])} of diag"
        else:
            value = (f"KE mean last/first tenth {fmt(c['last_over_first'])}, peak last/first tenth "
                     f"{fmt(c['peak_last_over_peak_first'])}, "
                     f"angular drift {fmt(c['angular_drift_rel'])} rel")
        rows.append([c["name"], c["steps"], c["particles"], value, c["description"]])
    return table(["check", "steps", "particles", "result", "setup"], rows)


# -------------------------------------------------------------------------------------------------
# command line


def _int_list(text: str) -> list[int]:
    try:
        out = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected comma-separated integers") from None
    if not out or min(out) < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: expected positive integers")
    return out


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scene", action="append", default=None,
                        help="bundled name, .yaml/.json file or ref:NAME (repeatable); default: "
                             + ", ".join(DEFAULT_SCENES))
    parser.add_argument("--device", default="cpu", help="cpu | cuda | cuda:N | auto")
    parser.add_argument("--duration", type=float, default=None,
                        help="simulated seconds of every run (default per scene: "
                             + ", ".join(f"{k} {v:g}" for k, v in DEFAULT_SCENES.items()) + ")")
    parser.add_argument("--substeps", type=_int_list, default=list(DEFAULT_SUBSTEPS), help="e.g. 1,2,4,8")
    parser.add_argument("--iterations", type=_int_list, default=list(DEFAULT_ITERATIONS), help="e.g. 1,2,4,8")
    parser.add_argument("--record-every", type=int, default=1, help="compare every k-th published step")
    parser.add_argument("--tolerance", type=float, default=DEFAULT_TOLERANCE,
                        help="RMS error / diagonal the recommended setting must meet")
    parser.add_argument("--timing-repeats", type=int, default=2,
                        help="timed passes over the sweep; the fastest counts (the reference is timed once)")
    parser.add_argument("--no-float64", action="store_true", help="no float64 rows (the reference stays float64)")
    parser.add_argument("--plot", metavar="PATH", default=None,
                        help="Pareto PNG; with several scenes PATH must contain {scene}")
    parser.add_argument("--markdown", metavar="PATH", default=None, help="write the Markdown tables to PATH")
    parser.add_argument("--physics", action="store_true", help="run the physical checks instead of the sweep")
    parser.add_argument("--json", metavar="PATH", default=None, help="also write the result as JSON to PATH")


def main(args) -> int:
    from .provenance import run_header
    from .report import emit

    if args.physics:
        r = run_physics(args.device)
        emit(run_header(None, [r["device"]]), physics_text(r), r, args.json)
        return 0 if all(c.get("finite", True) for c in r["checks"]) else 1
    scenes = args.scene or list(DEFAULT_SCENES)
    if args.plot and len(scenes) > 1 and "{scene}" not in args.plot:
        print("csm_bench accuracy: --plot needs {scene} in the path when several scenes run")
        return 2
    results, texts, md = [], [], []
    for name in scenes:
        r = run_accuracy(name, device=args.device, duration=args.duration, substeps=args.substeps,
                         iterations=args.iterations, record_every=args.record_every,
                         float64=not args.no_float64, tolerance=args.tolerance,
                         timing_repeats=max(1, args.timing_repeats))
        if args.plot:
            path = args.plot.replace("{scene}", r["scene"].replace(":", "_").replace("/", "_"))
            plot_accuracy(r, path)
            r["plot"] = path
        results.append(r)
        texts.append(accuracy_text(r) + (f"\n# plot: {r['plot']}" if args.plot else ""))
        md.append(f"### {r['scene']}\n\n" + accuracy_markdown(r))
    devices = sorted({r["device"] for r in results})
    emit(run_header(None, devices), "\n\n".join(texts), {"scenes": results} if len(results) > 1 else results[0],
         args.json)
    if args.markdown:
        Path(args.markdown).parent.mkdir(parents=True, exist_ok=True)
        Path(args.markdown).write_text("\n\n".join(md) + "\n", encoding="utf-8")
        print(f"# wrote {args.markdown}")
    return 0 if all(r["reference"]["finite"] for r in results) else 1
