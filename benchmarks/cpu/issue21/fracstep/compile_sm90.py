"""Compile the changed kernel modules (both precisions) for sm_90 as PTX, without a GPU."""
import tempfile
import warp as wp
wp.init()
from csm_ros.solver.data.precision import precision_of
from csm_ros.solver.kernels import scan
import csm_ros.solver.topology.fracture as tf
out = tempfile.mkdtemp()
mods = [scan, tf]
for prec in ("float32", "float64"):
    p = precision_of(prec)
    mods += [p.kernels("topology_change"), p.kernels("pieces")]
for m in mods:
    wp.compile_aot_module(wp.get_module(m.__name__), arch=90, module_dir=out, use_ptx=True)
    print("compiled for sm_90:", m.__name__)
