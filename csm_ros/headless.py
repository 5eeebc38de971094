"""csm_sim: run a scene headless (no ROS), printing a status line every second.

    csm_sim [--scene broken_heart] [--device auto] [--steps N] [--duration S] [--realtime-factor F]
            [--set material.stiffness=0.5 ...]
    csm_sim --build-kernels   # compile every solver CPU kernel into Warp's kernel cache, then exit
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

import yaml


def status_line(sim, steps_per_s: float, fractures: int, fragments: int) -> str:
    return (f"t={sim.time:8.3f} s  steps/s={steps_per_s:7.1f}  particles={sim.particle_count}  "
            f"clusters={sim.cluster_count}  fragments={fragments}  fractures={fractures}  device={sim.device}")


def build_kernels_command() -> int:
    """``--build-kernels``: every solver CPU kernel module compiled (or found in the cache)."""
    from csm_ros.solver.step.kernel_build import build_kernels

    start = time.perf_counter()
    count = build_kernels()
    print(f"csm_sim: {count} CPU kernel modules ready in {time.perf_counter() - start:.1f} s", flush=True)
    return 0


def main(argv=None) -> int:
    from csm_ros.scenes import SceneError, load_scene
    from csm_ros.solver import ParamError, Simulation, scene_params

    ap = argparse.ArgumentParser(prog="csm_sim", description=__doc__.splitlines()[0])
    ap.add_argument("--scene", default="broken_heart", help="bundled scene name or scene file")
    ap.add_argument("--device", default=None, help="auto | cpu | cuda | cuda:N")
    ap.add_argument("--steps", type=int, default=0, help="stop after this many steps (0: run until Ctrl-C)")
    ap.add_argument("--duration", type=float, default=0.0, help="stop after this many wall-clock seconds")
    ap.add_argument("--realtime-factor", type=float, default=None, help="0 runs as fast as possible")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="parameter override (YAML value)")
    ap.add_argument("--build-kernels", action="store_true",
                    help="compile every solver CPU kernel module into Warp's kernel cache and exit")
    args = ap.parse_args(argv)
    if args.build_kernels:
        return build_kernels_command()

    overrides = {}
    for item in args.set:
        name, _, value = item.partition("=")
        overrides[name.strip()] = yaml.safe_load(value)
    if args.device:
        overrides["solver.device"] = args.device
    if args.realtime_factor is not None:
        overrides["solver.realtime_factor"] = args.realtime_factor
    try:
        scene = load_scene(args.scene)
        params = scene_params(scene, overrides=overrides)
    except (SceneError, ParamError, KeyError) as exc:
        print(f"csm_sim: {exc}", file=sys.stderr)
        return 2
    print(f"csm_sim: scene '{scene.name}' ({scene.particle_count} particles), clustering ...", flush=True)
    sim = Simulation(scene, params)
    print(f"csm_sim: {sim.particle_count} particles, {sim.cluster_count} clusters on {sim.device}; "
          f"stages: {', '.join(sim.solver.pipeline.stages)}", flush=True)

    stop = {"now": False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    fractures = 0
    fragments = 1
    begin = start = last = time.perf_counter()
    steps_since = 0
    try:
        while not stop["now"]:
            report = sim.step()
            fractures += len(report.fractures)
            fragments = report.fragment_count
            steps_since += 1
            rtf = float(sim.params.solver_realtime_factor)
            now = time.perf_counter()
            if rtf > 0:  # pace: simulated time runs at rtf x wall time, never building a backlog
                ahead = sim.time / rtf - (now - start)
                if ahead > 0:
                    time.sleep(ahead)
                elif ahead < -1.0:
                    start = now - sim.time / rtf  # fell behind: drop the backlog instead of racing
                now = time.perf_counter()
            if now - last >= 1.0:
                print(status_line(sim, steps_since / (now - last), fractures, fragments), flush=True)
                last, steps_since = now, 0
            if (args.steps and sim.step_count >= args.steps) or (args.duration and now - begin >= args.duration):
                break
    except KeyboardInterrupt:
        pass
    print(status_line(sim, 0.0, fractures, fragments).replace("steps/s=    0.0  ", ""), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
