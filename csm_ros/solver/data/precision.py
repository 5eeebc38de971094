"""Floating-point precision of the solver (``solver.precision``): array types and kernels.

``float32`` (the default) runs the kernels of `csm_ros.solver.kernels` as written. ``float64``
runs the same kernels built in double precision: every module of the kernel package is
compiled a second time, as ``csm_ros.solver.kernels_f64.<module>``, from its own source with
the scalar types replaced (`DoubleKernels`):

* inside ``@wp.func``, ``@wp.kernel`` and ``@wp.struct`` definitions, ``float`` becomes
  ``wp.float64`` and every float literal ``c`` becomes ``wp.float64(c)``;
* everywhere in the module, ``wp.vec3``, ``wp.mat33`` and ``wp.quat`` become ``wp.vec3d``,
  ``wp.mat33d`` and ``wp.quatd``, and ``float`` in a ``wp.types.vector`` / ``wp.types.matrix``
  type definition becomes ``wp.float64``;
* module-level Python floats (tolerances a kernel reads as constants) become ``wp.float64``.

Explicitly sized types are left as written: ``wp.float32``, ``wp.vec3f`` and ``wp.mat33f``
would stay single precision in both builds (no kernel uses them today), and what a kernel
already accumulates in ``wp.float64`` / ``wp.vec3d`` stays so. There is one source of every kernel; the host code takes its kernels
and array types from the model's `Precision` (``model.precision``).

Why double precision: float32 positions are the noise floor of a chaotic run. On the
reference's brokenHeart run (a plastic heart pulled apart) a half-ulp perturbation of the
start grows to 1.7e-4 of the body's size in 60 frames, so no float32 step can follow the
double-precision reference C++ that closely (docs/PROFILES.md). float64 costs memory and
bandwidth: on the CPU it measured 0.93-0.98x of the float32 step time (benchmarks/RESULTS.md,
`csm_bench precision`); on a GPU the cost follows its float64 throughput.
"""

from __future__ import annotations

import ast
import importlib
import importlib.abc
import importlib.util
import linecache
import sys
from dataclasses import dataclass

import numpy as np
import warp as wp

from csm_ros.spec.params import PRECISIONS


_SINGLE = "csm_ros.solver.kernels"
_DOUBLE = "csm_ros.solver.kernels_f64"
#: Warp types that follow the precision (``wp.<name>`` -> ``wp.<double>``).
_DOUBLE_TYPES = {"vec3": "vec3d", "mat33": "mat33d", "quat": "quatd"}


@dataclass(frozen=True)
class Precision:
    """Types and kernels of one precision.

    Attributes:
        name: ``float32`` or ``float64``.
        real: Warp scalar type of positions, velocities and cluster data.
        vec3, mat33: Warp vector / matrix types of that scalar.
        np_real: the NumPy dtype of host copies uploaded to `real` arrays.
    """

    name: str
    real: type
    vec3: type
    mat33: type
    np_real: type

    @property
    def proxy_planes(self) -> type:
        """The matrix type of a self-collision proxy's half-spaces in this precision
        (`kernels/reference_collision.ProxyPlanes`)."""
        return self.kernels("reference_collision").ProxyPlanes

    def kernels(self, module: str):
        """The kernel module `module` (e.g. ``"shape_matching"``) built in this precision."""
        return importlib.import_module(f"{_SINGLE if self.name == 'float32' else _DOUBLE}.{module}")



def numpy_scalar(dtype) -> type:
    """The NumPy scalar type of a Warp array `dtype` (scalar, vector or matrix)."""
    return wp.dtype_to_numpy(getattr(dtype, "_wp_scalar_type_", dtype))


SINGLE = Precision("float32", wp.float32, wp.vec3, wp.mat33, np.float32)
DOUBLE = Precision("float64", wp.float64, wp.vec3d, wp.mat33d, np.float64)


def precision_of(name: str) -> Precision:
    """The `Precision` named `name` (one of `PRECISIONS`)."""
    if name == "float32":
        return SINGLE
    if name == "float64":
        return DOUBLE
    raise ValueError(f"unknown precision '{name}' (use {' or '.join(PRECISIONS)})")


# -- the double-precision build of the kernel package -----------------------------------------
def _is_warp_definition(node) -> bool:
    for dec in node.decorator_list:
        d = dec.func if isinstance(dec, ast.Call) else dec
        if (isinstance(d, ast.Attribute) and isinstance(d.value, ast.Name) and d.value.id == "wp"
                and d.attr in ("func", "kernel", "struct")):
            return True
    return False


def _wp(attr: str, like: ast.AST) -> ast.AST:
    return ast.copy_location(ast.Attribute(ast.Name("wp", ast.Load()), attr, ast.Load()), like)


class DoubleKernels(ast.NodeTransformer):
    """Rewrites a kernel module's syntax tree to double precision (the rules in the module
    docstring)."""

    def __init__(self):
        self._inside = 0  # depth of Warp definitions (and of vector/matrix type definitions)

    def _enter(self, node):
        self._inside += 1
        self.generic_visit(node)
        self._inside -= 1
        return node

    def visit_FunctionDef(self, node):
        if _is_warp_definition(node):
            return self._enter(node)
        return self.generic_visit(node)

    visit_ClassDef = visit_FunctionDef

    def visit_Call(self, node):
        f = node.func
        if (isinstance(f, ast.Attribute) and f.attr in ("vector", "matrix") and isinstance(f.value, ast.Attribute)
                and f.value.attr == "types"):
            return self._enter(node)
        return self.generic_visit(node)

    def visit_Attribute(self, node):
        self.generic_visit(node)
        if isinstance(node.value, ast.Name) and node.value.id == "wp" and node.attr in _DOUBLE_TYPES:
            node.attr = _DOUBLE_TYPES[node.attr]
        return node

    def visit_Name(self, node):
        if self._inside and node.id == "float":
            return _wp("float64", node)
        return node

    def visit_Constant(self, node):
        if self._inside and type(node.value) is float:
            return ast.copy_location(ast.Call(_wp("float64", node), [node], []), node)
        return node


def double_source(source: str) -> str:
    """The double-precision source of a kernel module's `source`."""
    tree = DoubleKernels().visit(ast.parse(source))
    return ast.unparse(ast.fix_missing_locations(tree))


class _DoubleLoader(importlib.abc.Loader):
    def create_module(self, spec):
        return None

    def exec_module(self, module):
        single = importlib.util.find_spec(_SINGLE + module.__name__[len(_DOUBLE):])
        with open(single.origin, encoding="utf-8") as f:
            source = double_source(f.read())
        # Warp reads a kernel's source back through linecache: register the generated text
        filename = f"<float64 build of {single.name}>"
        linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
        module.__file__ = filename
        exec(compile(source, filename, "exec"), module.__dict__)
        for key, value in list(module.__dict__.items()):
            if type(value) is float:  # a tolerance a kernel reads: a float64 constant
                module.__dict__[key] = wp.float64(value)


class _DoubleFinder(importlib.abc.MetaPathFinder):
    """Answers imports of ``csm_ros.solver.kernels_f64`` and its modules, nothing else."""

    def find_spec(self, name, path, target=None):
        if name == _DOUBLE:
            spec = importlib.util.spec_from_loader(name, None, is_package=True)
            spec.submodule_search_locations = []
            return spec
        if name.startswith(_DOUBLE + "."):
            return importlib.util.spec_from_loader(name, _DoubleLoader())
        return None


if not any(isinstance(f, _DoubleFinder) for f in sys.meta_path):
    sys.meta_path.append(_DoubleFinder())
