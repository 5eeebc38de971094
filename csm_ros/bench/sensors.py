"""What the perception outputs cost beside a step: the depth camera's render (+ its copy to the
host), the surface flags' computation (done only when the topology changes) and the surface-only
cloud against the full one, in alternating blocks with the step itself on one simulation.

    csm_bench sensors --scene bar --device cpu --width 320 --height 240 --rounds 10
"""

from __future__ import annotations

from .scene_source import load_bench_scene
from .speed import build_simulation
from .timing import interleaved, summarize


def run_sensors(scene_name: str, device: str, *, width: int, height: int, rounds: int, block: int,
                warmup: int) -> dict:
    import numpy as np

    from csm_ros.ros.pointcloud import FRAGMENT_PALETTE
    from csm_ros.ros.staging import CloudStaging
    from csm_ros.solver.sensors.depth import CameraSpec, DepthCamera
    from csm_ros.solver.sensors.surface import SurfaceSelector

    scene, notes = load_bench_scene(scene_name)
    sim, more = build_simulation(scene, device, {})
    x = sim.positions()
    centre, size = 0.5 * (x.min(0) + x.max(0)), float(np.linalg.norm(x.max(0) - x.min(0)))
    f = 0.9 * width  # about 58 degrees across
    spec = CameraSpec(width=width, height=height, fx=f, fy=f, cx=0.5 * (width - 1), cy=0.5 * (height - 1),
                      position=(float(centre[0]), float(centre[1]), float(centre[2] + 1.5 * size)),
                      orientation=(1.0, 0.0, 0.0, 0.0), near=0.01, far=10.0 * size)
    camera = DepthCamera(spec)
    selector = SurfaceSelector()
    staging = CloudStaging(FRAGMENT_PALETTE)

    def render():
        camera.begin(sim)
        return camera.finish()

    def surface():
        selector.invalidate()
        return selector.flags(sim)

    def cloud_all():
        staging.begin(sim)
        return staging.finish()

    def cloud_surface():
        staging.begin(sim, selector.flags(sim))
        return staging.finish()

    for _ in range(int(warmup)):
        sim.step()
        render()
        surface()
        cloud_all()
        cloud_surface()
    samples = interleaved({"step": sim.step, "camera": render, "surface_flags": surface, "cloud_all": cloud_all,
                           "cloud_surface": cloud_surface}, sim.device, rounds, block)
    depth = render().depth
    return {"scene": scene.name, "device": sim.device, "particles": sim.particle_count,
            "image": f"{width}x{height}", "pixels_hit": int(np.isfinite(depth).sum()),
            "surface_points": len(cloud_surface()) // 28, "stats": {k: summarize(v) for k, v in samples.items()},
            "notes": sorted(set(notes) | set(more))}


def add_arguments(p) -> None:
    p.add_argument("--scene", default="bar")
    p.add_argument("--device", default="auto")
    p.add_argument("--width", type=int, default=320)
    p.add_argument("--height", type=int, default=240)
    p.add_argument("--rounds", type=int, default=10, help="alternating rounds")
    p.add_argument("--block", type=int, default=5, help="calls per variant and round")
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--json", metavar="PATH", help="also write the result as JSON to PATH")


def main(args) -> int:
    import json

    r = run_sensors(args.scene, args.device, width=args.width, height=args.height, rounds=args.rounds,
                    block=args.block, warmup=args.warmup)
    print(f"{r['scene']} on {r['device']}: {r['particles']} particles, image {r['image']} "
          f"({r['pixels_hit']} pixels hit), surface cloud {r['surface_points']} points")
    print(f"  {'what':<14} {'mean':>9} {'median':>9} {'p99':>9} {'max':>9}  [ms]")
    for name, s in r["stats"].items():
        print(f"  {name:<14} {s['mean_ms']:9.3f} {s['median_ms']:9.3f} {s['p99_ms']:9.3f} {s['max_ms']:9.3f}")
    if args.json:
        with open(args.json, "w", encoding="utf-8") as f:
            json.dump(r, f, indent=2)
    return 0
