"""Every CPU kernel the solver may launch, compiled ahead of its first launch (``csm_sim --build-kernels``).

Warp compiles a kernel module the first time one of its kernels launches and keeps the result
in its kernel cache (``WARP_CACHE_PATH``, else a folder under the user's cache); later processes
load it from there in milliseconds. With an empty cache (a fresh machine, a changed kernel) the
first step of a scene, the first collider, a switch to float64 or to more CPU threads each wait
for their modules to compile: on a 2-core CPU some minutes for all of them. `build_kernels`
compiles them all at once, on every core (Warp's parallel module loading), so that none of those
waits happens later: the modules of `csm_ros.solver.kernels` in each precision
(`data/precision.py`), their row-range builds for the CPU's host threads (`host_threads.py`) and
the other solver modules that hold kernels.
"""

from __future__ import annotations

import importlib
import pkgutil

import warp as wp

from csm_ros.spec.params import PRECISIONS

#: Solver modules outside the kernel package that define kernels of their own.
OTHER_MODULES = ("csm_ros.solver.topology.fracture", "csm_ros.solver.step.host_threads")


def kernel_modules(precision: str) -> list:
    """The Python modules of `csm_ros.solver.kernels` built in `precision` (imported)."""
    from csm_ros.solver import kernels
    from csm_ros.solver.data.precision import precision_of

    p = precision_of(precision)
    return [p.kernels(info.name) for info in pkgutil.iter_modules(kernels.__path__) if not info.ispkg]


def build_kernels(precisions=PRECISIONS) -> int:
    """Compile (or load from the kernel cache) every solver kernel module for the CPU.

    The CPU only: there one build of a module serves every launch. On CUDA Warp builds a
    module once per thread-block size its kernels launch with (the cluster, scan and contact
    kernels each have their own), which this does not enumerate: CUDA modules build on first
    launch.

    Args:
        precisions: the `solver.precision` values to build (default: all).

    Returns:
        The number of Warp modules loaded.
    """
    from csm_ros.solver.step import host_threads

    names = []
    for precision in precisions:
        for module in kernel_modules(precision):
            names.append(module.__name__)
            if host_threads.row_build(module):
                names.append(f"{module.__name__}__rows")
    for name in OTHER_MODULES:
        importlib.import_module(name)
        names.append(name)
    modules = [wp.get_module(n) for n in names]
    modules = [m for m in modules if m.kernels or m.functions]
    wp.force_load(device="cpu", modules=modules, max_workers=host_threads.default_threads())
    return len(modules)
