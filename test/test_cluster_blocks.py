"""The GPU code paths, checked without a GPU.

* Cluster kernels spread a cluster's members over the lanes of a thread block
  (`kernels/reductions.py`). Warp runs CPU blocks one lane wide, so the ordinary CPU tests take
  the serial path; here the oracle and physics tests run again in a subprocess with
  `warp.config.enable_cpu_blocks` on (CSM_CPU_BLOCKS=1, see conftest.py), so the multi-lane
  strides and block reductions are exercised too.
* The contact pass (one block of lanes per particle) likewise, over the collision tests.
* Every kernel module compiles for CUDA (PTX for sm_90, the H100/H200), which catches CUDA-only
  code-generation errors on a machine without a GPU.
"""

import importlib
import os
import pkgutil
import subprocess
import sys

import warp as wp

import csm_ros.solver.kernels as kernels_pkg

from csm_ros.solver.kernels.reductions import CLUSTER_BLOCK

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def test_multi_lane_cluster_reductions_match_the_oracle_on_cpu():
    env = dict(os.environ, CSM_CPU_BLOCKS="1")
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", "cpu",
         "test/test_solver_oracle.py", "test/test_solver_physics.py"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=1200)
    tail = (r.stdout + r.stderr)[-3000:]
    assert r.returncode == 0, tail
    assert " passed" in tail and "failed" not in tail, tail


def test_multi_lane_contact_pass_on_cpu():
    """The contact pass runs one block of `CONTACT_LANES` lanes per particle on CUDA: the
    collision tests again with multi-lane CPU blocks (the lanes split the grid cells)."""
    env = dict(os.environ, CSM_CPU_BLOCKS="1")
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", "not cuda", "test/test_interactions.py"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=1200)
    tail = (r.stdout + r.stderr)[-3000:]
    assert r.returncode == 0, tail
    assert " passed" in tail and "failed" not in tail, tail


def test_multi_lane_topology_change_on_cpu():
    """The fracture kernels run one block per cluster on CUDA (the split's side ranks are a
    block-wide scan): the device-vs-oracle fracture tests again with multi-lane CPU blocks."""
    env = dict(os.environ, CSM_CPU_BLOCKS="1")
    r = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", "random_pulled_boxes and cpu",
         "test/test_fracture_device.py"],
        cwd=REPO, env=env, capture_output=True, text=True, timeout=1200)
    tail = (r.stdout + r.stderr)[-3000:]
    assert r.returncode == 0, tail
    assert " passed" in tail and "failed" not in tail, tail


def test_block_dim_is_real_with_cpu_blocks(tmp_path):
    """The subprocess above only proves something if CPU blocks really are wider than one lane."""
    code = (
        "import warp as wp\n"
        "wp.config.enable_cpu_blocks = True\n"
        "from csm_ros.solver.kernels.reductions import launch_per_cluster, block_sum\n"
        "@wp.kernel\n"
        "def k(out: wp.array(dtype=int)):\n"
        "    c, lane = wp.tid()\n"
        "    n = block_sum(int(1))\n"
        "    if lane == 0:\n"
        "        out[c] = n\n"
        "out = wp.zeros(3, dtype=int, device='cpu')\n"
        "launch_per_cluster(k, 3, inputs=[], outputs=[out], device='cpu')\n"
        "print('LANES', out.numpy().tolist())\n")
    script = tmp_path / "lanes.py"  # Warp reads a kernel's source from its file
    script.write_text(code)
    r = subprocess.run([sys.executable, str(script)], cwd=REPO, capture_output=True, text=True, timeout=600,
                       env=dict(os.environ, PYTHONPATH=REPO))
    assert r.returncode == 0, r.stderr[-2000:]
    assert f"LANES [{CLUSTER_BLOCK}, {CLUSTER_BLOCK}, {CLUSTER_BLOCK}]" in r.stdout


def test_every_kernel_module_compiles_for_cuda(tmp_path):
    names = [m.name for m in pkgutil.iter_modules(kernels_pkg.__path__)]
    modules = [importlib.import_module(f"csm_ros.solver.kernels.{n}") for n in names]
    modules.append(importlib.import_module("csm_ros.solver.step.solver"))
    modules.append(importlib.import_module("csm_ros.solver.topology.fracture"))
    compiled = []
    for mod in modules:
        if not any(isinstance(v, wp.Kernel) for v in vars(mod).values()):
            continue
        out = wp.compile_aot_module(mod, arch=90, module_dir=tmp_path, use_ptx=True)
        assert out and all(p.exists() and p.stat().st_size > 0 for p in out), mod.__name__
        compiled.append(mod.__name__)
    assert {"csm_ros.solver.kernels.shape_matching", "csm_ros.solver.kernels.strain_limit",
            "csm_ros.solver.kernels.collision"} <= set(compiled)
