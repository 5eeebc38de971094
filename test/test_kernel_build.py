"""`kernel_build.build_kernels`: every module a run launches is built before it (no compile later)."""

import json
import subprocess
import sys
from pathlib import Path

import warp as wp

from csm_ros.solver.step.kernel_build import build_kernels, kernel_modules
from csm_ros.spec.params import PRECISIONS


def cpu_builds() -> dict:
    """Warp module name -> the CPU builds it holds (their keys: block size and hash variant)."""
    import warp._src.context as ctx

    return {name: frozenset(key for key, e in m.execs.items() if e is not None)
            for name, m in ctx.user_modules.items() if name.startswith("csm_ros.")}


def test_every_kernel_module_is_built_in_every_precision_with_its_row_ranges():
    assert build_kernels() > 0
    built = {name for name, keys in cpu_builds().items() if keys}
    for precision in PRECISIONS:
        for module in kernel_modules(precision):
            if wp.get_module(module.__name__).kernels:
                assert module.__name__ in built
                assert f"{module.__name__}__rows" in built


RUN_AFTER_BUILD = """
import json, sys
from csm_ros.scenes import load_scene
from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.step.kernel_build import build_kernels
sys.path.insert(0, sys.argv[1])
from test_kernel_build import cpu_builds
build_kernels()
before = cpu_builds()
for scene_name, overrides, steps in [("gripper", {}, 20), ("twisting_bar_fracture", {}, 5),
                                     ("bar", {"solver.precision": "float64"}, 5),
                                     ("broken_heart", {"solver.cpu_threads": 2}, 3)]:
    scene = load_scene(scene_name)
    sim = Simulation(scene, scene_params(scene, overrides=overrides))
    for _ in range(steps):
        sim.step()
new = {name: sorted(map(str, keys - before.get(name, frozenset()))) for name, keys in cpu_builds().items()}
print(json.dumps({name: keys for name, keys in new.items() if keys}))
"""


def test_a_run_after_the_build_compiles_nothing():
    """Colliders, fracture, float64 and two host threads, in a process of their own (no module
    loaded by another test): every module they launch was built before."""
    out = subprocess.run([sys.executable, "-c", RUN_AFTER_BUILD, str(Path(__file__).parent)],
                         capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stderr[-2000:]
    assert json.loads(out.stdout.strip().splitlines()[-1]) == {}


def test_csm_sim_builds_the_kernels(capsys):
    from csm_ros.headless import main

    assert main(["--build-kernels"]) == 0
    assert "CPU kernel modules ready" in capsys.readouterr().out
