"""``csm_bench``: benchmarks of the clustered-shape-matching solver and node.

    csm_bench speed     --scene NAME --device DEV --steps N [--warmup W] [--profile] [--free-running]
    csm_bench scale     --device DEV [--sizes 20k,80k,...] [--steps N] [--plot PATH]
    csm_bench compare   --scene NAME
    csm_bench reference [--device DEV] [--steps N] [--filter GLOB]
    csm_bench pruning   --scene NAME [--device DEV]
    csm_bench graph     --scene NAME [--device DEV] [--steps N]
    csm_bench precision --scene NAME [--device DEV] [--steps N]   (float64 against float32)
    csm_bench threads   [--scenes A,B] [--threads 1,2,4,N] [--steps N]   (CPU host-thread scaling)
    csm_bench launches  --scene NAME [--device DEV]   (device operations per step, as a CUDA graph records them)
    csm_bench node      --scene broken_heart --seconds S [--realtime-factor F]
    csm_bench conformance [--profile reference_2016|csm] [--run TEXT] [--frames N]
    csm_bench stability | accuracy | conformance   (csm_ros/bench/stability.py, accuracy.py, conformance.py)
    csm_bench sensors   --scene NAME [--device DEV] [--width W --height H]   (depth camera, surface cloud)

NAME: a bundled scene (``broken_heart``, ``bar``), a .yaml / reference .json file, or
``ref:NAME`` for a reference scene (``ref:brokenHeart``). Every subcommand prints a table under
a header (command, date, commit, Warp version, device) and writes ``{"header", "result"}`` to
``--json PATH``.
"""

from __future__ import annotations

import argparse
import importlib
import importlib.util
import os
import sys

import warp as wp

from csm_ros.spec.params import PRECISIONS

wp.config.quiet = True

#: Subcommands implemented in their own modules by other parts of the project, loaded lazily.
EXTERNAL_SUBCOMMANDS = {
    "stability": "csm_ros.bench.stability",
    "accuracy": "csm_ros.bench.accuracy",
    "conformance": "csm_ros.bench.conformance",
    "colliders": "csm_ros.bench.colliders",
    "sensors": "csm_ros.bench.sensors",
}


def _device(name: str) -> str:
    from csm_ros.solver.data.model import resolve_device

    return resolve_device(name)


def parse_sizes(text: str) -> list[int]:
    """``"20k,80000,1.5M"`` -> [20000, 80000, 1500000]."""
    out = []
    for item in text.split(","):
        item = item.strip().lower()
        if not item:
            continue
        mult = {"k": 1_000, "m": 1_000_000}.get(item[-1], 1)
        value = float(item[:-1] if mult != 1 else item) * mult
        if value < 1:
            raise argparse.ArgumentTypeError(f"size {item!r} must be at least 1 particle")
        out.append(int(round(value)))
    if not out:
        raise argparse.ArgumentTypeError("no sizes given")
    return out


def _block_dim(text):
    v = int(text)
    if not 1 <= v <= 1024:
        raise argparse.ArgumentTypeError(f"{text!r}: a CUDA thread block holds 1 to 1024 threads")
    return v


def _positive(kind):
    def conv(text):
        v = kind(text)
        if v <= 0:
            raise argparse.ArgumentTypeError(f"{text!r} must be positive")
        return v
    return conv


def _nonneg_int(text):
    v = int(text)
    if v < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return v


# -- subcommand handlers ---------------------------------------------------------------------------
def cmd_speed(args, argv) -> int:
    from .provenance import run_header
    from .report import emit
    from .speed import run_speed, speed_text

    dev = _device(args.device)
    steps = args.steps if args.steps else (200 if dev.startswith("cuda") else 100)
    overrides = dict(args.set or [])
    if args.precision != "float32":
        overrides["solver.precision"] = args.precision
    r = run_speed(args.scene, dev, steps=steps, warmup=args.warmup,
                  profile_steps=args.profile_steps if args.profile else 0,
                  overrides=overrides or None, free_running=args.free_running)
    emit(run_header(argv, [dev]), speed_text(r), r, args.json)
    return 0


def cmd_compare(args, argv) -> int:
    from .provenance import cuda_available, run_header
    from .report import emit
    from .speed import compare_text, run_compare

    devices = ["cpu"] + (["cuda:0"] if cuda_available() else [])
    r = run_compare(args.scene, steps=args.steps, warmup=args.warmup)
    emit(run_header(argv, devices), compare_text(r), r, args.json)
    return 0


def cmd_scale(args, argv) -> int:
    from .provenance import run_header
    from .report import emit
    from .scale import default_sizes, plot_scale, run_scale, scale_text

    dev = _device(args.device)
    sizes = args.sizes or list(default_sizes(dev))
    steps = args.steps if args.steps else (100 if dev.startswith("cuda") else 20)
    r = run_scale(dev, sizes, steps=steps, warmup=args.warmup, plastic=args.plastic, fracture=args.fracture,
                  particles_per_cluster=args.particles_per_cluster, budget_s=args.budget_s)
    header = run_header(argv, [dev])
    if args.plot:
        plot_scale(r, args.plot)
        r["plot"] = args.plot
    emit(header, scale_text(r) + (f"\n# plot: {args.plot}" if args.plot else ""), r, args.json)
    return 0


def cmd_reference(args, argv) -> int:
    from .provenance import run_header
    from .reference import reference_text, run_reference
    from .report import emit

    dev = _device(args.device)
    r = run_reference(dev, steps=args.steps, warmup=args.warmup, pattern=args.filter, budget_s=args.budget_s)
    emit(run_header(argv, [dev]), reference_text(r), r, args.json)
    return 0


def cmd_pruning(args, argv) -> int:
    from .provenance import run_header
    from .pruning import pruning_text, run_pruning
    from .report import emit

    dev = _device(args.device)
    r = run_pruning(args.scene, dev, steps=args.steps, warmup=args.warmup, block=args.block,
                    publish_repeats=args.publish_repeats, keep_features=args.keep_features)
    emit(run_header(argv, [dev]), pruning_text(r), r, args.json)
    return 0


def cmd_graph(args, argv) -> int:
    from .graph_replay import graph_text, run_graph
    from .provenance import run_header
    from .report import emit

    dev = _device(args.device)
    r = run_graph(args.scene, dev, steps=args.steps, warmup=args.warmup, block=args.block)
    emit(run_header(argv, [dev]), graph_text(r), r, args.json)
    return 0


def cmd_precision(args, argv) -> int:
    from .precision import precision_text, run_precision
    from .provenance import run_header
    from .report import emit

    dev = _device(args.device)
    r = run_precision(args.scene, dev, steps=args.steps, warmup=args.warmup, block=args.block)
    emit(run_header(argv, [dev]), precision_text(r), r, args.json)
    return 0


def cmd_threads(args, argv) -> int:
    from .provenance import run_header
    from .report import emit
    from .threads import DEFAULT_SCENES, default_thread_counts, run_threads, threads_text

    scenes = [s for s in (args.scenes or ",".join(DEFAULT_SCENES)).split(",") if s]
    threads = args.threads or default_thread_counts()
    r = run_threads(scenes, threads, steps=args.steps, warmup=args.warmup, block=args.block)
    emit(run_header(argv, ["cpu"]), threads_text(r), r, args.json)
    return 0


def cmd_launches(args, argv) -> int:
    from .launches import launches_text, run_launches
    from .provenance import run_header
    from .report import emit

    dev = _device(args.device)
    r = run_launches(args.scene, dev, warmup=args.warmup, steps=args.steps)
    emit(run_header(argv, [dev]), launches_text(r), r, args.json)
    return 0


def _setting(text: str) -> tuple:
    """NAME=VALUE of a node/solver parameter (`csm_ros.spec.params`), the value as its type."""
    from csm_ros.spec.params import SPEC_BY_NAME

    name, sep, value = text.partition("=")
    spec = SPEC_BY_NAME.get(name.strip())
    if not sep or spec is None:
        raise argparse.ArgumentTypeError(f"{text!r}: give NAME=VALUE with NAME a parameter, e.g. "
                                         "solver.constraint_iterations=1")
    kind = type(spec.default)
    try:
        if kind is bool:
            return spec.name, value.strip().lower() in ("1", "true", "yes", "on")
        return spec.name, kind(value) if kind in (int, float, str) else value
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: {value!r} is not a {kind.__name__}") from None


def _thread_counts(text: str) -> list[int]:
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: thread counts are integers, e.g. 1,2,4,16") from None
    if not out or any(t < 1 for t in out):
        raise argparse.ArgumentTypeError(f"{text!r}: give thread counts of at least 1")
    return out


def cmd_node(args, argv) -> int:
    from .node_e2e import node_text, run_node
    from .provenance import run_header
    from .report import emit
    from .scene_source import resolve_scene_source

    scene = resolve_scene_source(args.scene)
    if os.path.exists(scene):
        scene = os.path.abspath(scene)
    dev = _device(args.device)
    r = run_node(scene, seconds=args.seconds, device=dev, realtime_factor=args.realtime_factor,
                 startup_timeout=args.startup_timeout)
    r["scene_argument"] = args.scene
    emit(run_header(argv, [dev]), node_text(r), r, args.json)
    return 0 if r["clouds_received"] > 0 else 1


def _not_available(name: str, reason: str):
    def handler(args, argv) -> int:
        print(f"csm_bench {name}: not available ({reason})", file=sys.stderr)
        return 2
    return handler


def _external(name: str, module_name: str, sub: argparse.ArgumentParser):
    """Register `name` from `module_name` (its ``add_arguments(parser)`` and ``main(args)``)
    if importable; otherwise a handler that says it is not available."""
    reason = f"{module_name.replace('.', '/')}.py is not part of this installation"
    try:
        found = importlib.util.find_spec(module_name) is not None
    except (ImportError, ValueError):
        found = False
    if found:
        try:
            module = importlib.import_module(module_name)
            module.add_arguments(sub)
            return lambda args, argv: int(module.main(args) or 0)
        except Exception as exc:  # noqa: BLE001 - a broken optional module must not break csm_bench
            reason = f"{module_name} failed to load: {type(exc).__name__}: {exc}"
    sub.set_defaults(accepts_any_arguments=True)
    return _not_available(name, reason)


def _alternating_parser(subs, name: str, parents, help: str, *, scene: str, steps: int, warmup: int,
                        block: int) -> argparse.ArgumentParser:
    """A subcommand that times variants of one scene in alternating blocks (bench.speed.alternating_variants)."""
    p = subs.add_parser(name, parents=parents, help=help)
    p.add_argument("--scene", default=scene)
    p.add_argument("--device", default="auto")
    p.add_argument("--steps", type=_positive(int), default=steps, help="timed steps of each variant")
    p.add_argument("--warmup", type=_nonneg_int, default=warmup)
    p.add_argument("--block", type=_positive(int), default=block, help="steps per alternating block")
    return p


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="csm_bench", description=__doc__.splitlines()[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.splitlines()[2:]))
    subs = ap.add_subparsers(dest="command", required=True, metavar="SUBCOMMAND")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--json", metavar="PATH", help="also write the result as JSON to PATH")
    kernels = argparse.ArgumentParser(add_help=False)
    kernels.add_argument("--cluster-block", type=_block_dim, default=None, metavar="N",
                         help="threads per cluster in the cluster kernels on CUDA (default: "
                              "csm_ros.solver.kernels.reductions.CLUSTER_BLOCK)")
    kernels.add_argument("--capture-after", type=_nonneg_int, default=None, metavar="N",
                         help="steps without a change before the step is captured as a graph again "
                              "(default: csm_ros.solver.step.solver.CAPTURE_AFTER_STEPS)")

    p = subs.add_parser("speed", parents=[common, kernels], help="ms per step of one scene, per-stage breakdown")
    p.add_argument("--scene", default="broken_heart", help="bundled name, .yaml/.json file or ref:NAME")
    p.add_argument("--device", default="auto", help="auto | cpu | cuda | cuda:N")
    p.add_argument("--steps", type=_nonneg_int, default=0, help="timed steps (default 100 on cpu, 200 on cuda)")
    p.add_argument("--warmup", type=_nonneg_int, default=10, help="untimed steps first (compile, graph capture)")
    p.add_argument("--profile", action="store_true", help="add a per-stage breakdown from a profiled pass")
    p.add_argument("--profile-steps", type=_positive(int), default=20, help="steps of the profiled pass")
    p.add_argument("--precision", choices=PRECISIONS, default="float32", help="solver.precision")
    p.add_argument("--free-running", action="store_true",
                   help="also time the steps free-running (a run of its own: no synchronisation or read between steps)")
    p.add_argument("--set", type=_setting, action="append", metavar="NAME=VALUE",
                   help="a parameter for the scene (repeatable), e.g. solver.constraint_iterations=1")
    p.set_defaults(handler=cmd_speed)

    p = subs.add_parser("scale", parents=[common, kernels], help="size sweep on synthetic bodies")
    p.add_argument("--device", default="auto")
    p.add_argument("--sizes", type=parse_sizes, default=None,
                   help="particle counts, e.g. 20k,80k,320k (default: cpu up to 320k, cuda up to 4M)")
    p.add_argument("--steps", type=_nonneg_int, default=0, help="timed steps per size (default 20 cpu, 100 cuda)")
    p.add_argument("--warmup", type=_nonneg_int, default=3)
    p.add_argument("--budget-s", type=_positive(float), default=20.0, help="stop timing a size after this many s")
    p.add_argument("--particles-per-cluster", type=_positive(float), default=200.0)
    p.add_argument("--plastic", action="store_true", help="plastic flow on (yield 0, flow rate 10)")
    p.add_argument("--fracture", action="store_true", help="fracture detection on (toughness 0.12)")
    p.add_argument("--plot", metavar="PATH", help="write a log-log PNG plot of ms/step against particles")
    p.set_defaults(handler=cmd_scale)

    p = subs.add_parser("compare", parents=[common, kernels], help="the same scene on cpu and cuda:0, with the ratio")
    p.add_argument("--scene", default="broken_heart")
    p.add_argument("--steps", type=_positive(int), default=100)
    p.add_argument("--warmup", type=_nonneg_int, default=10)
    p.set_defaults(handler=cmd_compare)

    p = subs.add_parser("reference", parents=[common], help="the reference scene files, one line each")
    p.add_argument("--device", default="auto")
    p.add_argument("--steps", type=_positive(int), default=20)
    p.add_argument("--warmup", type=_nonneg_int, default=3)
    p.add_argument("--budget-s", type=_positive(float), default=20.0)
    p.add_argument("--filter", metavar="GLOB", default=None,
                   help="glob on the path below inputFiles/ ('*' for all; default: scenes with published timings)")
    p.set_defaults(handler=cmd_reference)

    p = _alternating_parser(subs, "pruning", [common, kernels], "saving of the pruned pipeline and of skipped publishing",
                            scene="bar", steps=60, warmup=5, block=5)
    p.add_argument("--publish-repeats", type=_positive(int), default=30)
    p.add_argument("--keep-features", action="store_true",
                   help="keep the scene's plasticity/fracture instead of making it elastic-only")
    p.set_defaults(handler=cmd_pruning)

    p = _alternating_parser(subs, "graph", [common, kernels], "graph replay against launching every kernel",
                            scene="broken_heart", steps=300, warmup=10, block=10)
    p.set_defaults(handler=cmd_graph)

    p = _alternating_parser(subs, "precision", [common, kernels], "solver.precision float64 against float32",
                            scene="broken_heart", steps=300, warmup=10, block=10)
    p.set_defaults(handler=cmd_precision)

    p = subs.add_parser("threads", parents=[common, kernels],
                        help="CPU step time at 1, 2, 4, ... N host threads (solver.cpu_threads), alternating")
    p.add_argument("--scenes", default=None, help="comma-separated scenes (default: every bundled scene)")
    p.add_argument("--threads", type=_thread_counts, default=None,
                   help="thread counts, the first is the baseline (default: 1, 2, 4, ... every core)")
    p.add_argument("--steps", type=_positive(int), default=200, help="timed steps of each thread count")
    p.add_argument("--warmup", type=_nonneg_int, default=20)
    p.add_argument("--block", type=_positive(int), default=10, help="steps per alternating block")
    p.set_defaults(handler=cmd_threads)

    p = subs.add_parser("launches", parents=[common],
                        help="device operations per step (the launch sequence a CUDA graph of the step records)")
    p.add_argument("--scene", default="bar")
    p.add_argument("--device", default="cpu")
    p.add_argument("--steps", type=_positive(int), default=3, help="steps counted")
    p.add_argument("--warmup", type=_nonneg_int, default=20)
    p.set_defaults(handler=cmd_launches)

    p = subs.add_parser("node", parents=[common], help="the real node end to end with one subscriber")
    p.add_argument("--scene", default="broken_heart")
    p.add_argument("--seconds", type=_positive(float), default=10.0, help="measurement window [s]")
    p.add_argument("--device", default="cpu")
    p.add_argument("--realtime-factor", type=float, default=1.0, help="0 steps as fast as possible")
    p.add_argument("--startup-timeout", type=_positive(float), default=120.0, help="[s] to the first cloud")
    p.set_defaults(handler=cmd_node)

    for name, module_name in EXTERNAL_SUBCOMMANDS.items():
        p = subs.add_parser(name, help=f"{name} benchmark (from {module_name})")
        p.set_defaults(handler=_external(name, module_name, p))
    return ap


def main(argv: list[str] | None = None) -> int:
    from .scene_source import SceneUnavailable

    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    args, unknown = parser.parse_known_args(argv)
    if unknown and not getattr(args, "accepts_any_arguments", False):
        parser.error(f"unrecognized arguments: {' '.join(unknown)}")
    if getattr(args, "cluster_block", None):
        from csm_ros.solver.kernels import reductions

        reductions.CLUSTER_BLOCK = int(args.cluster_block)  # read at every cluster-kernel launch
    if getattr(args, "capture_after", None) is not None:
        from csm_ros.solver.step import solver

        solver.CAPTURE_AFTER_STEPS = int(args.capture_after)  # read at every step
    try:
        return int(args.handler(args, argv) or 0)
    except SceneUnavailable as exc:
        print(f"csm_bench {args.command}: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
