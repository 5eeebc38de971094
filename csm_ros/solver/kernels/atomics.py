"""Integer atomics that are atomic on every device, the CPU's host threads included.

Warp's CPU ``wp.atomic_add`` / ``wp.atomic_min`` are plain read-modify-writes (a CPU launch runs
its threads one after another), so `step.host_threads` runs a kernel that uses them on one
thread. The functions here are real atomics on both devices: CUDA's ``atomicAdd`` /
``atomicMin`` and, on the CPU, the compiler's ``__atomic`` builtins (relaxed order: the barriers
between the passes of a threaded step order what they write). A kernel that uses them instead
may be split over the host threads (native functions are not scanned for atomics there), and
must then be correct in any interleaving: these kernels use them only where the result does
not depend on the order (a count's total, a minimum), or where a later pass restores the
order (the provisional slots of `particle_grid.key_particles`).

`a`: a contiguous int32 array; `i`: the element; `v`: the operand. Each returns the element's
value before the operation, like Warp's.
"""

import warp as wp


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return atomicAdd(a.data + i, v);
#else
    return __atomic_fetch_add(a.data + i, v, __ATOMIC_RELAXED);
#endif
""")
def fetch_add(a: wp.array(dtype=int), i: int, v: int) -> int:
    """a[i] += v, atomically on every device; the old value."""
    ...


@wp.func_native("""
#if defined(__CUDA_ARCH__)
    return atomicMin(a.data + i, v);
#else
    int* p = a.data + i;
    int old = __atomic_load_n(p, __ATOMIC_RELAXED);
    while (v < old && !__atomic_compare_exchange_n(p, &old, v, true, __ATOMIC_RELAXED, __ATOMIC_RELAXED)) {
    }
    return old;
#endif
""")
def fetch_min(a: wp.array(dtype=int), i: int, v: int) -> int:
    """a[i] = min(a[i], v), atomically on every device; the old value."""
    ...
