"""Host threads: the CPU step spread over a pool of threads (``solver.cpu_threads``).

A Warp CPU launch runs its ``dim`` threads one after another on the calling thread, and costs
about 15-20 ns per thread of its launch dimension whatever the thread does. This module makes
the heavy passes of a CPU step run on several cores, and only over the live rows.

**Row-range kernels.** `launch` (the launch call of the step's passes, in place of
``wp.launch`` / ``wp.launch_tiled``) runs a CPU kernel through its *row-range variant*. The
variants of a kernel module are built once, from the module's own source, into the Warp module
``<module>__rows`` (`_rows_namespace`; the same idea as the float64 build of `precision`):
every ``@wp.func`` is copied with the block reductions ``block_sum(v)`` / ``block_max(v)``
replaced by ``v`` (over the one lane of a CPU block Warp returns its input; the shared tile it
goes through hangs off a static pointer of the compiled module, which two threads would share),
and every kernel body becomes a ``@wp.func`` of the row index (``p = wp.tid()`` becomes a
parameter; a cluster kernel's ``c, lane = wp.tid()`` gets ``lane = 0`` and ``wp.block_dim()``
1, what the CPU ran before). A new kernel of launch dimension 1 loops that function over rows.
When the body starts with ``if p >= active[SLOT]: return`` (the live-count guard of
`kernels/active`; any bound that does not read the row, ``t.active[SLOT]``, a counter sum, may
stand there, after assignments of plain names that do not read it either, `_live_bound`) the
loop ends at ``min(dim, active[SLOT])``, read on the device when it runs:
the loop covers the live rows only, and a captured step still follows a fracture. Every row
computes what the original kernel computed for it, with the same code, so results do not
depend on the thread count (bit for bit), and one thread reproduces the original kernels.

**One graph for the pool.** With T > 1 threads, `capture` records two graphs, whatever T
(recording runs nothing on the CPU: Warp's APIC records launches into a byte stream, at tens
of microseconds per launch). Part 0's graph is the step: its Python code also records
everything that does not go through `launch` (memsets, copies, scans, device loops, kernels
that must run alone); it logs a *program* of its split launches, barriers, `run_if`
conditionals and `capture_while` loops, and that program, recorded once more, is the graph
that every other part replays (all at once, each on its own thread: a replay only reads its
graph). Nothing in it names a part: in a split launch the first `parts` threads to arrive
(an arrival counter per launch) claim chunks of rows from a row counter (real atomics,
`rows_claim`: dynamic, so the contacts of one impact, a few hundred rows in 20 000, still
spread), and a later one returns at once. Between dependent passes both graphs hold a *spin
barrier* (`spin_barrier`: native C++ with ``__atomic`` builtins, generation counting, so it
works across replays) that all T parts pass. A split launch is preceded by a barrier unless
nothing was recorded since the previous barrier (the APIC operation count tells), and followed
by one: anything part 0 runs alone sits between two barriers that every part passes. A
`run_if` condition is read by every part between two barriers, so all parts take the same
branch.

**The pool.** Pool thread k (part k of every threaded graph) replays, once for its life, a
graph of one `worker_loop` launch recorded for it when it starts (a ctypes call: without the
GIL): wait for a start on its own word of the pool's mailbox words (`_Pool.go`), replay the
graph its mailbox names (through Warp's own CPU replay function), wait again. Part 0's graph
starts parts 1..T-1 first (`signal`), after `ThreadedGraph.launch` wrote its other graph into
their mailboxes (a write, only where another graph was named: a pool thread reads its
mailbox only after a start, and between steps every part has passed the last barrier). So a
step costs the pool threads no Python and no GIL, starting T threads costs about a
microsecond, and switching between graphs of several simulations costs nothing. Waiting
threads pause-spin briefly, then sleep on a futex until woken (`SPIN_PAUSES`), so an idle pool
costs no CPU and an oversubscribed host loses no time slices to spinning. One threaded step
runs at a time in the process (`_Pool.lock`: simulations stepped from several Python threads
share the pool).

**What runs alone.** Warp's CPU ``atomic_add/min/max`` are plain read-modify-writes, so a kernel
that uses an atomic (itself or in a function it calls) or updates an array element in place
(``a[i] += x``) runs on part 0 over all its rows, except the kernels of `FLAG_ATOMIC_KERNELS`,
whose atomics only raise a counter read as "nonzero" (a lost increment cannot turn a nonzero
count into zero; the counter's value can then differ between thread counts, never what the step
does). A kernel that needs a real atomic uses those of `kernels/atomics.py` (``__atomic``
builtins; native functions are not scanned) and splits; it answers for a result that does not
depend on the order (a count's total, a minimum) or that a later pass puts in order. A pass
whose order matters (an appended list, a prefix sum) splits as a kernel of `CHUNK_KERNELS`: one
row per fixed chunk of rows, walked in order, the chunks' partial results combined in chunk
order by a later pass (`kernels/scan.py`, the CPU build of `kernels/particle_grid.py`), so the
result is the one-thread result, whichever thread took which chunk. Kernels with other tile
operations, kernels whose index is not a plain ``wp.tid()`` assignment, launches of few rows
(`MIN_ROWS_PER_PART`) and the eager (uncaptured) steps run on the calling thread. A small scene
uses fewer threads (`PARTICLES_PER_THREAD` of its particles as loaded per thread:
`threads_for`), and the automatic count (``cpu_threads`` = 0) only the cores other processes
leave free (`host_load`).

CUDA launches are exactly ``wp.launch`` / ``wp.launch_tiled`` as before; ``cpu_threads`` is
ignored there. So are CPU blocks wider than one lane (``warp.config.enable_cpu_blocks``): the
kernels then launch as written, on one thread.
"""

from __future__ import annotations

import ast
import atexit
import ctypes
import inspect
import linecache
import sys
import textwrap
import threading

import warp as wp

from csm_ros.solver.step import host_load

#: Kernels whose atomics only raise a "nonzero" flag or counter (safe on several threads).
FLAG_ATOMIC_KERNELS = frozenset({
    "strain_limit_iteration",  # binding[iteration] += 1 where the limit binds: read as nonzero
    "cluster_centres",  # counters[CANDIDATES], counters[OUTLIER_HINT]: read as nonzero (run_if, outlier_fits)
    "outlier_mark",  # counters[CHANGED]: read as nonzero (run_if)
    "cull_check",  # counters[CULLED] (not read), counters[CHANGED]: read as nonzero
    "particle_keep",  # counters[REMOVED]: read as nonzero (whether a step removed particles)
})
#: Kernels whose row is a chunk of a pass (many rows of work walked in order on one thread): a
#: split launch hands them out one at a time, from 2 rows on, as it does a cluster kernel's.
CHUNK_KERNELS = frozenset({
    "count_first_cells", "place_first_cells",  # particle_grid: GRID_CHUNK particles a row
    "_scan_chunk_sums", "_scan_chunks",  # scan: SCAN_CHUNK elements a row
    "fragment_runs",  # collision: BOX_CHUNK particles a row
    "piece_sizes_by_chunk",  # pieces: PIECE_CHUNK particles a row
})
#: Launch CPU kernels through their row-range variants (False: as written, one thread; for
#: comparisons).
ROW_KERNELS = True
#: Fewest rows per part for a kernel of one thread per row (a particle pass: tens of ns per
#: row); a kernel of one block per row (a cluster pass: microseconds per row) splits at 2.
MIN_ROWS_PER_PART = 512
#: A scene with fewer particles (as loaded: `model.initial_counts`) than this per thread uses
#: fewer threads (one below twice this).
PARTICLES_PER_THREAD = 1000


def default_threads() -> int:
    """The cores this process may run on (`host_load.process_cpus`: its affinity mask)."""
    return max(1, len(host_load.process_cpus()))


def split_parts() -> int:
    """The most parts a split launch recorded now may take: the threads of the threaded capture
    being recorded, 1 outside one. For a caller that chooses between a one-thread method and a
    split one (`kernels/scan.Scanner`, `contact/particle_grid.ParticleGridBuilder`, the
    fragment boxes of `contact/collisions`)."""
    rec = _recorder
    return 1 if rec is None else rec.parts


def threads_for(cpu_threads: int, particles: int) -> int:
    """Threads a step of `particles` particles uses when ``solver.cpu_threads`` is
    `cpu_threads` (0: `default_threads`)."""
    t = int(cpu_threads) if int(cpu_threads) > 0 else default_threads()
    return max(1, min(t, int(particles) // PARTICLES_PER_THREAD))


# -- the spin barrier and the start signal ------------------------------------------------------
#: How a waiting thread waits (native C++): ``__builtin_ia32_pause`` for the first
#: `SPIN_PAUSES` polls (`START_SPIN_PAUSES` for a pool thread waiting for the next step, so
#: that steps run back to back find it awake), then it sleeps on a futex (Linux; woken by the
#: last arrival or the start signal; time-outs of 1 ms at a barrier, 100 ms between steps,
#: where the start word itself is the futex word, so no wake is missed): an idle pool costs
#: no CPU, and
#: an oversubscribed host (a shared machine) loses no time slices to spinning threads. Off
#: Linux, or without libc's ``syscall``, it keeps polling with ``sched_yield``. The libc
#: functions come in as addresses: the JIT-compiled kernel declares none itself.
SPIN_PAUSES = 2048
START_SPIN_PAUSES = 32768
#: A barrier gives up (and the step raises) after this many 1 ms sleeps: a part that never
#: comes is a bug, and hanging the process would hide it.
BARRIER_SLEEPS = 60000

_NATIVE_WAIT = r"""
#if !defined(__CUDA_ARCH__)
#if defined(__x86_64__)
#define CSM_SYS_FUTEX 202
#elif defined(__aarch64__)
#define CSM_SYS_FUTEX 98
#endif
#if defined(__x86_64__) || defined(__i386__)
#define CSM_PAUSE() __builtin_ia32_pause()
#elif defined(__aarch64__)
#define CSM_PAUSE() __builtin_arm_yield()
#else
#define CSM_PAUSE()
#endif
typedef long (*csm_syscall_t)(long, ...);
typedef void (*csm_yield_t)();  // (the result is not read)
struct csm_timespec { long sec; long nsec; };
// Wait while *word == value: pause-spin `spins` polls, then sleep on the futex of `word` (time-out
// `nsec`; `*sleepers` counts the sleepers, so a waker makes the system call only when one sleeps)
// or yield. False when it gave up after `give_up` sleeps (-1: never gives up).
auto csm_wait = [](int* word, int value, int* sleepers, int spins, long nsec, int give_up,
                   unsigned long long syscall_fn, unsigned long long yield_fn) -> bool {
    int polls = 0, sleeps = 0;
    while (__atomic_load_n(word, __ATOMIC_ACQUIRE) == value) {
        if (polls < spins) {
            ++polls;
            CSM_PAUSE();
            continue;
        }
#if defined(CSM_SYS_FUTEX)
        if (syscall_fn != 0) {
            __atomic_add_fetch(sleepers, 1, __ATOMIC_SEQ_CST);
            if (__atomic_load_n(word, __ATOMIC_SEQ_CST) == value) {
                struct csm_timespec ts = {0, nsec};
                ((csm_syscall_t)syscall_fn)((long)CSM_SYS_FUTEX, (long)word, (long)128 /* FUTEX_WAIT_PRIVATE */, (long)value, (long)&ts, (long)0, (long)0);
            }
            __atomic_sub_fetch(sleepers, 1, __ATOMIC_SEQ_CST);
        } else
#endif
        if (yield_fn != 0)
            ((csm_yield_t)yield_fn)();
        if (give_up >= 0 && ++sleeps > give_up)
            return false;
    }
    return true;
};
#endif
"""

_BARRIER_SNIPPET = _NATIVE_WAIT + r"""
#if !defined(__CUDA_ARCH__)
    int* s = state.data;  // [0] arrivals, [1] generation, [2] timed out, [3] sleepers
    const int gen = __atomic_load_n(s + 1, __ATOMIC_SEQ_CST);
    if (__atomic_add_fetch(s, 1, __ATOMIC_ACQ_REL) == parts) {
        __atomic_store_n(s, 0, __ATOMIC_RELAXED);
        __atomic_store_n(s + 1, gen + 1, __ATOMIC_SEQ_CST);
#if defined(CSM_SYS_FUTEX)
        if (__atomic_load_n(s + 3, __ATOMIC_SEQ_CST) > 0 && syscall_fn != 0)
            ((csm_syscall_t)syscall_fn)((long)CSM_SYS_FUTEX, (long)(s + 1), (long)129 /* FUTEX_WAKE_PRIVATE */, (long)0x7fffffff, (long)0, (long)0, (long)0);
#endif
    } else if (!csm_wait(s + 1, gen, s + 3, spin_pauses, 1000000L, give_up, syscall_fn, yield_fn)) {
        __atomic_store_n(s + 2, 1, __ATOMIC_RELEASE);  // a part never came (a bug): do not hang
    }
#endif
"""

#: The pool's mailbox words (`_Pool.go`): `GO_STRIDE` ints per part k (its own cache line),
#: from ``GO_STRIDE * k``: [0] events (starts and the exit; the futex word), [1] exit asked,
#: [2] sleeping, [3] a replay failed, [4] events seen.
GO_STRIDE = 16
#: The most parts a threaded graph has (``solver.cpu_threads`` is at most 1024).
MAX_PARTS = 1024

_WORKER_SNIPPET = _NATIVE_WAIT + r"""
#if !defined(__CUDA_ARCH__)
    typedef bool (*csm_replay_t)(void*);
    int* w = go.data + 16 * part;  // (GO_STRIDE)
    for (;;) {
        csm_wait(w, w[4], w + 2, spin_pauses, 100000000L, -1, syscall_fn, yield_fn);
        const int events = __atomic_load_n(w, __ATOMIC_ACQUIRE);
        w[4] = events;
        if (__atomic_load_n(w + 1, __ATOMIC_ACQUIRE) != 0)
            break;  // the pool is shutting down
        void* graph = (void*)mailbox.data[part];  // (written before the start: see the signal)
        if (graph != 0 && !((csm_replay_t)replay_fn)(graph))
            __atomic_store_n(w + 3, 1, __ATOMIC_RELEASE);
    }
#endif
"""

_SIGNAL_SNIPPET = _NATIVE_WAIT + r"""
#if !defined(__CUDA_ARCH__)
    for (int k = first; k < last; ++k) {
        int* w = go.data + 16 * k;  // (GO_STRIDE)
        if (exit_)
            __atomic_store_n(w + 1, 1, __ATOMIC_SEQ_CST);
        __atomic_add_fetch(w, 1, __ATOMIC_SEQ_CST);
#if defined(CSM_SYS_FUTEX)
        if (__atomic_load_n(w + 2, __ATOMIC_SEQ_CST) > 0 && syscall_fn != 0)
            ((csm_syscall_t)syscall_fn)((long)CSM_SYS_FUTEX, (long)w, (long)129 /* FUTEX_WAKE_PRIVATE */, (long)1, (long)0, (long)0, (long)0);
#endif
    }
#endif
"""


@wp.func_native(_BARRIER_SNIPPET)
def _barrier_wait(state: wp.array(dtype=wp.int32), parts: int, syscall_fn: wp.uint64, yield_fn: wp.uint64,
                  spin_pauses: int, give_up: int): ...


@wp.func_native(_WORKER_SNIPPET)
def _worker_loop(go: wp.array(dtype=wp.int32), part: int, mailbox: wp.array(dtype=wp.uint64), replay_fn: wp.uint64,
                 syscall_fn: wp.uint64, yield_fn: wp.uint64, spin_pauses: int): ...


@wp.func_native(_SIGNAL_SNIPPET)
def _signal(go: wp.array(dtype=wp.int32), first: int, last: int, exit_: int, syscall_fn: wp.uint64): ...


@wp.kernel
def spin_barrier(state: wp.array(dtype=wp.int32), parts: int, syscall_fn: wp.uint64, yield_fn: wp.uint64,
                 spin_pauses: int, give_up: int):
    """Wait until `parts` threads reached this barrier (``state``: int [4], zero at first)."""
    _barrier_wait(state, parts, syscall_fn, yield_fn, spin_pauses, give_up)


@wp.kernel
def worker_loop(go: wp.array(dtype=wp.int32), part: int, mailbox: wp.array(dtype=wp.uint64), replay_fn: wp.uint64,
                syscall_fn: wp.uint64, yield_fn: wp.uint64, spin_pauses: int):
    """Pool thread `part`'s life: wait for a start (``go``'s events word of the part), replay
    the graph ``mailbox[part]`` names (an APIC state, through `replay_fn`), wait again; return
    when the pool shuts down."""
    _worker_loop(go, part, mailbox, replay_fn, syscall_fn, yield_fn, spin_pauses)


@wp.kernel
def signal(go: wp.array(dtype=wp.int32), first: int, last: int, exit_: int, syscall_fn: wp.uint64):
    """Start pool threads `first`..`last` - 1 (a real atomic on each one's events word, and a
    wake if it sleeps); with `exit_`, shut them down instead."""
    _signal(go, first, last, exit_, syscall_fn)


def _libc_address(name: str) -> int:
    try:
        return int(ctypes.cast(getattr(ctypes.CDLL(None), name), ctypes.c_void_p).value or 0)
    except (AttributeError, OSError):
        return 0


_SYSCALL = wp.uint64(_libc_address("syscall") if sys.platform.startswith("linux") else 0)
_YIELD = wp.uint64(_libc_address("sched_yield"))


def _barrier(state: wp.array, parts: int, device) -> None:
    wp.launch(spin_barrier, dim=1, inputs=[state, parts, _SYSCALL, _YIELD, int(SPIN_PAUSES), int(BARRIER_SLEEPS)],
              device=device)


@wp.func_native("""
#if !defined(__CUDA_ARCH__)
    return __atomic_fetch_add(claims.data + slot, chunk, __ATOMIC_RELAXED);
#else
    return 0;
#endif
""")
def rows_claim(claims: wp.array(dtype=wp.int32), slot: int, chunk: int) -> int:
    """The first of the next `chunk` rows of a split launch (``claims[slot]`` counts the rows
    handed out, a real atomic: Warp's CPU ``atomic_add`` is not one)."""
    ...


# -- row-range kernels --------------------------------------------------------------------------
class RowKernel:
    """The row-range variant of one kernel (`kernel`) and how it may be split."""

    def __init__(self, kernel, rows_kernel, *, splittable: bool, per_block: bool):
        self.kernel = kernel
        self.rows = rows_kernel
        self.splittable = splittable
        self.per_block = per_block  # one block (a cluster) or one chunk (`CHUNK_KERNELS`) per row

    def min_rows(self) -> int:
        return 2 if self.per_block else MIN_ROWS_PER_PART


def _is_call(node, attr: str) -> bool:
    f = node.func if isinstance(node, ast.Call) else None
    return (isinstance(f, ast.Attribute) and f.attr == attr and isinstance(f.value, ast.Name)
            and f.value.id == "wp")


#: Block-wide reductions (`kernels/reductions.py`): over one lane (the CPU) the value itself.
_ONE_LANE_REDUCTIONS = ("block_sum", "block_max")


class _OneLane(ast.NodeTransformer):
    """``block_sum(v)`` / ``block_max(v)`` -> ``v``: Warp's CPU reduction over a block of one
    lane returns its input (``tile_reduce_impl``'s block-dim-1 path), but it goes through a
    shared tile, whose storage pointer is a static of the compiled module: two threads running
    kernels of one module at once would share it."""

    def visit_Call(self, node):
        self.generic_visit(node)
        if isinstance(node.func, ast.Name) and node.func.id in _ONE_LANE_REDUCTIONS and len(node.args) == 1:
            return node.args[0]
        return node


class _RowBody(ast.NodeTransformer):
    """``wp.tid()`` -> the row name, ``wp.block_dim()`` -> 1 (CPU blocks are one lane wide)."""

    def __init__(self, row: str):
        self.row = row

    def visit_Call(self, node):
        self.generic_visit(node)
        if _is_call(node, "tid"):
            return ast.copy_location(ast.Name(self.row, ast.Load()), node)
        if _is_call(node, "block_dim"):
            return ast.copy_location(ast.Constant(1), node)
        return node


def _decorator(node) -> str | None:
    """``"func"`` / ``"kernel"`` for a ``@wp.func`` / ``@wp.kernel`` definition, else None."""
    for dec in node.decorator_list:
        call = isinstance(dec, ast.Call)
        d = dec.func if call else dec
        if isinstance(d, ast.Attribute) and isinstance(d.value, ast.Name) and d.value.id == "wp":
            if d.attr == "kernel" or (d.attr == "func" and not call):
                return d.attr
    return None


def _warp_function(namespace: dict, node):
    """The user ``wp.Function`` a call node names in `namespace`, or None."""
    f = node.func
    obj = None
    if isinstance(f, ast.Name):
        obj = namespace.get(f.id)
    elif isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and f.value.id != "wp":
        obj = getattr(namespace.get(f.value.id), f.attr, None)
    if isinstance(obj, wp.Function) and getattr(obj, "func", None) is not None and obj.native_snippet is None:
        return obj
    return None


def _scan_calls(tree, namespace: dict, seen: set) -> tuple[bool, bool]:
    """(atomics, tiles): whether a definition, or a user function it calls, uses an atomic (or
    updates an array element in place) / a tile operation."""
    atomics = tiles = False
    for node in ast.walk(tree):
        if isinstance(node, ast.Call):
            f = node.func
            if isinstance(f, ast.Attribute) and isinstance(f.value, ast.Name) and f.value.id == "wp":
                atomics |= f.attr.startswith("atomic_")
                tiles |= f.attr.startswith("tile") or f.attr == "untile"
            fn = _warp_function(namespace, node)
            if fn is not None and id(fn) not in seen:
                seen.add(id(fn))
                try:
                    sub = ast.parse(textwrap.dedent(inspect.getsource(fn.func)))
                except (OSError, TypeError):
                    return True, True
                a, t = _scan_calls(sub, fn.func.__globals__, seen)
                atomics, tiles = atomics or a, tiles or t
        elif isinstance(node, ast.AugAssign) and isinstance(node.target, ast.Subscript):
            atomics = True
    return atomics, tiles


def _names(node) -> set:
    return {n.id for n in ast.walk(node) if isinstance(n, ast.Name)}


def _calls_atomic(node) -> bool:
    return any(isinstance(n, ast.Call) and isinstance(n.func, ast.Attribute) and n.func.attr.startswith("atomic_")
               for n in ast.walk(node))


def _live_bound(body: list, row: str):
    """(prefix, bound) when `body` starts with row-independent assignments to plain names (the
    prefix, e.g. ``n_live = t.active[PARTICLES] + w.counters[CLONES]``) followed by the guard
    ``if row >= BOUND (or ...): return`` (or ``row > B``: BOUND = B + 1) whose BOUND does not
    read the row; else None. Rows at or past BOUND do nothing, so the rows kernel stops there."""
    prefix = []
    for stmt in body:
        if (isinstance(stmt, ast.If) and not stmt.orelse and len(stmt.body) == 1
                and isinstance(stmt.body[0], ast.Return) and stmt.body[0].value is None):
            test = stmt.test
            if isinstance(test, ast.BoolOp) and isinstance(test.op, ast.Or):
                test = test.values[0]
            if (isinstance(test, ast.Compare) and len(test.ops) == 1 and isinstance(test.ops[0], (ast.GtE, ast.Gt))
                    and isinstance(test.left, ast.Name) and test.left.id == row
                    and row not in _names(test.comparators[0]) and not _calls_atomic(test.comparators[0])):
                bound = test.comparators[0]
                if isinstance(test.ops[0], ast.Gt):
                    bound = ast.BinOp(bound, ast.Add(), ast.Constant(1))
                needed, kept = _names(bound), []
                for pre in reversed(prefix):  # (only the assignments the bound reads)
                    if pre.targets[0].id in needed:
                        kept.insert(0, pre)
                        needed |= _names(pre.value)
                return kept, bound
            return None
        if (isinstance(stmt, ast.Assign) and len(stmt.targets) == 1 and isinstance(stmt.targets[0], ast.Name)
                and stmt.targets[0].id != row and row not in _names(stmt.value) and not _calls_atomic(stmt.value)):
            prefix.append(stmt)
            continue
        return None
    return None


def _row_defs(fn: ast.FunctionDef):
    """(source of the row function and the rows kernel of kernel definition `fn` (one-lane
    already), per_block), or None when its index is not a plain ``wp.tid()`` assignment."""
    body = list(fn.body)
    if body and isinstance(body[0], ast.Expr) and isinstance(body[0].value, ast.Constant):
        body = body[1:]  # the docstring
    per_block = False
    lane = None
    row = None
    for i, stmt in enumerate(body):
        if isinstance(stmt, ast.Assign) and len(stmt.targets) == 1 and _is_call(stmt.value, "tid"):
            t = stmt.targets[0]
            if isinstance(t, ast.Name):
                row = t.id
            elif (isinstance(t, ast.Tuple) and len(t.elts) == 2
                  and all(isinstance(e, ast.Name) for e in t.elts)):
                row, lane, per_block = t.elts[0].id, t.elts[1].id, True
            else:
                return None
            del body[i]
            break
    tids = sum(1 for s in body for n in ast.walk(s) if isinstance(n, ast.Call) and _is_call(n, "tid"))
    if row is None:
        if tids == 0:
            return None
        row = "rows_tid_"  # wp.tid() used inside expressions (``a[wp.tid()] = 0``)
    elif tids:
        return None
    if lane is not None and lane != "_":
        body.insert(0, ast.parse(f"{lane} = int(0)").body[0])
    body = [_RowBody(row).visit(s) for s in body]
    arg_names = [a.arg for a in fn.args.args]
    bound = _live_bound(body, row)
    name = fn.name
    fdef = ast.FunctionDef(name=f"{name}__row", args=ast.arguments(
        posonlyargs=[], args=list(fn.args.args) + [ast.arg(row, ast.Name("int", ast.Load()))], kwonlyargs=[],
        kw_defaults=[], defaults=[]), body=body or [ast.Pass()], decorator_list=[ast.parse("wp.func").body[0].value],
        returns=None, type_params=[])
    call_args = ", ".join(arg_names)
    limit = ""
    if bound is not None:
        limit = "".join(f"    {ast.unparse(stmt)}\n" for stmt in bound[0])
        limit += f"    rows_count_ = wp.min(rows_count_, {ast.unparse(bound[1])})\n"
    call = f"{name}__row({call_args}{', ' if call_args else ''}rows_i_)"
    rows = (f"@wp.kernel\n"
            f"def {name}__rows({', '.join(ast.unparse(a) for a in fn.args.args)}, rows_n_: int, rows_parts_: int,"
            f" rows_claims_: wp.array(dtype=wp.int32), rows_slot_: int, rows_chunk_: int):\n"
            f"    rows_count_ = rows_n_\n{limit}"
            f"    if rows_slot_ < 0:\n"
            f"        for rows_i_ in range(0, rows_count_):\n"
            f"            {call}\n"
            f"    elif rows_claim(rows_claims_, 2 * rows_slot_ + 1, 1) < rows_parts_:\n"
            f"        rows_first_ = rows_claim(rows_claims_, 2 * rows_slot_, rows_chunk_)\n"
            f"        while rows_first_ < rows_count_:\n"
            f"            for rows_i_ in range(rows_first_, wp.min(rows_first_ + rows_chunk_, rows_count_)):\n"
            f"                {call}\n"
            f"            rows_first_ = rows_claim(rows_claims_, 2 * rows_slot_, rows_chunk_)\n")
    return ast.unparse(ast.fix_missing_locations(fdef)) + "\n\n\n" + rows, per_block


_rows_lock = threading.RLock()
_namespaces: dict[str, dict] = {}  # kernel module name -> the namespace of its row-range build
_rows: dict[int, RowKernel | None] = {}


def _rows_namespace(module) -> dict:
    """The row-range build of kernel module `module`: its ``@wp.func`` definitions one lane
    wide (`_OneLane`), a row function and a rows kernel per kernel, executed in a copy of the
    module's namespace (structs and constants stay the module's own) as the Warp module
    ``<module>__rows``; imported functions of sibling modules are replaced by their builds."""
    name = module.__name__
    if name in _namespaces:
        return _namespaces[name]
    package = name.rpartition(".")[0]
    namespace = dict(vars(module))
    namespace["__name__"] = f"{name}__rows"
    namespace["wp"] = wp
    namespace["rows_claim"] = rows_claim
    for key, value in list(namespace.items()):
        owner = getattr(getattr(value, "func", None), "__module__", None) if isinstance(value, wp.Function) else None
        if owner and owner != name and owner.rpartition(".")[0] == package and owner in sys.modules:
            namespace[key] = _rows_namespace(sys.modules[owner]).get(value.func.__name__, value)
    tree = ast.parse(inspect.getsource(module))
    funcs, kernels = [], []
    for node in tree.body:
        kind = _decorator(node) if isinstance(node, ast.FunctionDef) else None
        if kind == "func":
            funcs.append(ast.unparse(ast.fix_missing_locations(_OneLane().visit(node))))
        elif kind == "kernel":
            node = _OneLane().visit(node)
            got = _row_defs(node)
            if got is not None:
                kernels.append((node, got))
    source = "\n\n\n".join(funcs + [src for _, (src, _) in kernels]) + "\n"
    filename = f"<row-range build of {name}>"
    linecache.cache[filename] = (len(source), None, source.splitlines(True), filename)
    exec(compile(source, filename, "exec"), namespace)
    options = wp.get_module(name).options
    wp.get_module(f"{name}__rows").options.update(
        {k: options[k] for k in ("enable_backward", "fast_math", "mode") if k in options})
    info = {}
    for node, (_, per_block) in kernels:
        atomics, tiles = _scan_calls(node, namespace, set())
        if not tiles:
            info[node.name] = (namespace[f"{node.name}__rows"], (not atomics) or node.name in FLAG_ATOMIC_KERNELS,
                               per_block or node.name in CHUNK_KERNELS)
    namespace["__row_kernels__"] = info
    _namespaces[name] = namespace
    return namespace


def row_build(module) -> bool:
    """Build the row-range variants of kernel module `module` now (`kernel_build`); False
    where its source cannot be read or transformed (its kernels then launch as written)."""
    with _rows_lock:
        try:
            _rows_namespace(module)
        except (OSError, TypeError, SyntaxError):
            return False
    return True


def row_kernel(kernel) -> RowKernel | None:
    """The row-range variant of `kernel` (None: it has none and launches as written). The
    variants of all kernels of the kernel's module are built together, into one Warp module
    (one compilation)."""
    got = _rows.get(id(kernel), False)
    if got is not False:
        return got
    with _rows_lock:
        module = sys.modules.get(kernel.func.__module__)
        rk = None
        if module is not None and getattr(module, kernel.func.__name__, None) is kernel:
            try:
                got = _rows_namespace(module)["__row_kernels__"].get(kernel.func.__name__)
            except (OSError, TypeError, SyntaxError):
                got = None
            if got is not None:
                rk = RowKernel(kernel, got[0], splittable=got[1], per_block=got[2])
        _rows[id(kernel)] = rk
        return rk


# -- recording the parts ------------------------------------------------------------------------
#: Split launches of a threaded graph that claim rows (two counters each: the rows handed out and
#: the threads that came); a launch beyond them runs on part 0 alone.
CLAIM_SLOTS = 4096
#: Claims per thread of a split launch of one thread per row (a block-per-row launch claims one row at a time).
CLAIMS_PER_THREAD = 8

_no_claims: dict = {}


def _static_claims(device) -> wp.array:
    """A placeholder claims array for launches that are not split (slot -1)."""
    key = str(device)
    if key not in _no_claims:
        _no_claims[key] = wp.zeros(1, dtype=wp.int32, device=device)
    return _no_claims[key]


class _Split:
    """One split launch, the same in every part's graph: the first `parts` threads to arrive
    (``claims[2 * slot + 1]`` counts them) claim chunks of rows from ``claims[2 * slot]``
    (dynamic, so a pass whose work sits in a few rows, the contacts of one impact, still
    spreads); a later one returns at once."""

    __slots__ = ("rows", "args", "n", "parts", "device", "claims", "slot", "chunk")

    def __init__(self, rk: RowKernel, args, n, parts, device, claims, slot):
        self.rows, self.args, self.n, self.parts, self.device = rk.rows, args, n, parts, device
        self.claims, self.slot = claims, slot
        self.chunk = 1 if rk.per_block else max(32, n // (parts * CLAIMS_PER_THREAD))

    def launch(self) -> None:
        wp.launch(self.rows, dim=1, inputs=[*self.args, self.n, self.parts, self.claims, self.slot, self.chunk],
                  device=self.device)


class _Barrier:
    __slots__ = ()


class _If:
    __slots__ = ("condition", "program")

    def __init__(self, condition, program):
        self.condition, self.program = condition, program


class _While:
    __slots__ = ("condition", "program")

    def __init__(self, condition, program):
        self.condition, self.program = condition, program


class _Recorder:
    """Part 0's capture: logs the program the other parts replay."""

    def __init__(self, parts: int, barrier: wp.array, device):
        self.parts, self.state, self.device = parts, barrier, device
        self.claims = wp.zeros(2 * CLAIM_SLOTS, dtype=wp.int32, device=device)
        self.program: list = []
        self.splits = 0
        self._count_at_barrier = -1  # APIC operation count right after the last barrier

    def _op_count(self) -> int:
        from warp._src.context import runtime  # noqa: PLC0415
        cap = runtime._apic_capture
        return int(runtime.core.wp_apic_get_operation_count(cap.apic_state)) if cap is not None else -2

    def barrier(self, *, if_needed: bool = False) -> None:
        if if_needed and self._op_count() == self._count_at_barrier:
            return
        _barrier(self.state, self.parts, self.device)
        self.program.append(_Barrier())
        self._count_at_barrier = self._op_count()

    def split(self, rk: RowKernel, args: list, n: int, parts: int) -> bool:
        """Record a split launch (False: no claim slot is left, the caller launches it alone)."""
        if self.splits >= CLAIM_SLOTS:
            return False
        self.barrier(if_needed=True)
        item = _Split(rk, args, n, parts, self.device, self.claims, self.splits)
        self.splits += 1
        item.launch()
        self.program.append(item)
        self.barrier()
        return True


_recorder: _Recorder | None = None  # set while part 0 of a threaded step is captured


def _replay(program: list, state: wp.array, parts: int, device) -> None:
    """Record `program` (part 0's log) again: the graph every other part runs."""
    for item in program:
        if isinstance(item, _Split):
            item.launch()
        elif isinstance(item, _Barrier):
            _barrier(state, parts, device)
        elif isinstance(item, _While):
            wp.capture_while(item.condition, lambda sub=item.program: _replay(sub, state, parts, device))
        else:
            wp.capture_if(item.condition, on_true=lambda sub=item.program: _replay(sub, state, parts, device))


def launch(kernel, dim, *, inputs=(), outputs=(), device=None, block_dim: int | None = None) -> None:
    """Launch `kernel` over `dim` rows like ``wp.launch`` (``wp.launch_tiled`` with
    `block_dim`). On CUDA exactly that; on the CPU through the kernel's row-range variant:
    over the live rows, and split over the threads of a threaded capture (module docstring)."""
    dev = wp.get_device(device)
    # (with ``warp.config.enable_cpu_blocks`` a CPU block has many lanes: launched as written)
    rows = dev.is_cpu and ROW_KERNELS and not getattr(wp.config, "enable_cpu_blocks", False)
    rk = row_kernel(kernel) if rows else None
    if isinstance(dim, (list, tuple)):
        n = int(dim[0]) if len(dim) == 1 else None
    else:
        n = int(dim)
    if rk is None or n is None:
        if block_dim is None:
            wp.launch(kernel, dim=dim, inputs=inputs, outputs=outputs, device=dev)
        else:
            wp.launch_tiled(kernel, dim=dim, inputs=inputs, outputs=outputs, device=dev, block_dim=block_dim)
        return
    args = [*inputs, *outputs]
    rec = _recorder
    if rec is not None and rk.splittable:
        parts = min(rec.parts, n // rk.min_rows())
        if parts > 1 and rec.split(rk, args, int(n), parts):
            return
    wp.launch(rk.rows, dim=1, inputs=[*args, int(n), 1, _static_claims(dev), -1, 1], device=dev)


def run_if(condition: wp.array, fn) -> None:
    """``wp.capture_if(condition, on_true=fn)`` on the CPU; inside a threaded capture every part
    records the same conditional (read between barriers)."""
    rec = _recorder
    if rec is None:
        wp.capture_if(condition, on_true=fn)
        return
    rec.barrier(if_needed=True)
    outer, sub = rec.program, []
    rec.program = sub
    try:
        wp.capture_if(condition, on_true=fn)
    finally:
        rec.program = outer
    outer.append(_If(condition, sub))
    rec.barrier()


def capture_while(condition: wp.array, fn) -> None:
    """``wp.capture_while(condition, fn)``; inside a threaded capture every part records the
    same loop: each round starts with a barrier (every part has read the condition) and ends
    with one (every write of the round is done before the condition is read again), after
    which part 0 resets the row counters of the round's split launches."""
    rec = _recorder
    if rec is None or not condition.device.is_cpu:
        wp.capture_while(condition, fn)
        return
    rec.barrier(if_needed=True)
    outer, sub = rec.program, []

    def body():
        rec.barrier()
        first = rec.splits
        fn()
        rec.barrier(if_needed=True)
        if rec.splits > first:
            # the next round's splits claim their rows again: part 0 resets their counters
            # (between this barrier and the next round's first)
            rec.claims[2 * first:2 * rec.splits].zero_()
    rec.program = sub
    try:
        wp.capture_while(condition, body)
    finally:
        rec.program = outer
    outer.append(_While(condition, sub))
    rec.barrier()


# -- the pool and the threaded graph ------------------------------------------------------------
def _address(value) -> int:
    return int(getattr(value, "value", value) or 0)


class _Worker:
    """Pool thread `index` (part `index` of every threaded graph): it replays, once, a graph of
    one `worker_loop` launch recorded for it (a ctypes call: without the GIL), which runs the
    graph its mailbox names at each start signal until the pool shuts down. So a step costs
    the thread no Python and no GIL, and handing it another graph is a mailbox write."""

    def __init__(self, index: int, loop_graph):
        from warp._src.context import runtime  # noqa: PLC0415
        self.index = index
        self.loop = loop_graph
        self._replay = runtime.core.wp_apic_cpu_replay_state
        self.thread = threading.Thread(target=self._run, name=f"csm-host-{index}", daemon=True)
        self.thread.start()

    def _run(self) -> None:
        self._replay(self.loop.apic_state)  # (returns when the pool shuts down)


class _Pool:
    """The pool threads, their mailbox words (`go`, `GO_STRIDE` ints a part) and mailboxes (the
    APIC state each replays at its next start)."""

    def __init__(self):
        self.workers: list[_Worker] = []
        self.go = None
        self.mailbox = None
        self._mail = None  # numpy view of `mailbox`
        self.assigned: list = []  # graph of each part's mailbox (kept alive while named there)
        #: held while a threaded step runs or is captured (one at a time in the process)
        self.lock = threading.RLock()

    def grow(self, parts: int, device) -> None:
        """Start pool threads up to part `parts` - 1 (outside a capture: each records its loop)."""
        from warp._src.context import runtime  # noqa: PLC0415
        if self.go is None:
            self.go = wp.zeros(GO_STRIDE * MAX_PARTS, dtype=wp.int32, device="cpu")
            self.mailbox = wp.zeros(MAX_PARTS, dtype=wp.uint64, device="cpu")
            self._mail = self.mailbox.numpy()
            self.assigned = [None] * MAX_PARTS
        replay_fn = wp.uint64(_address(ctypes.cast(runtime.core.wp_apic_cpu_replay_state, ctypes.c_void_p)))
        while len(self.workers) < parts - 1:
            k = len(self.workers) + 1
            with wp.ScopedCapture(device=device) as cap:
                wp.launch(worker_loop, dim=1, inputs=[self.go, k, self.mailbox, replay_fn, _SYSCALL, _YIELD,
                                                      int(START_SPIN_PAUSES)], device=device)
            self.workers.append(_Worker(k, cap.graph))

    def assign(self, graph) -> None:
        """Name `graph`'s worker part in the mailboxes of parts 1..parts-1 (they are waiting: the
        last step passed its final barrier, and they read the mailbox only after a start)."""
        state = graph.worker_state
        for k in range(1, graph.parts):
            if self.assigned[k] is not graph:
                self._mail[k] = state
                self.assigned[k] = graph

    def failed(self, parts: int) -> bool:
        go = self.go.numpy()
        return bool(go[GO_STRIDE * 1 + 3:GO_STRIDE * parts:GO_STRIDE].any())

    def shut_down(self) -> None:
        with self.lock:
            if self.workers:
                wp.launch(signal, dim=1, inputs=[self.go, 1, len(self.workers) + 1, 1, _SYSCALL], device="cpu")
                for w in self.workers:
                    w.thread.join(timeout=1.0)


_pool = _Pool()
atexit.register(_pool.shut_down)


def _count(program: list) -> tuple[int, int]:
    splits = barriers = 0
    for item in program:
        if isinstance(item, _Split):
            splits += 1
        elif isinstance(item, _Barrier):
            barriers += 1
        else:
            s, b = _count(item.program)
            splits, barriers = splits + s, barriers + b
    return splits, barriers


class ThreadedGraph:
    """A captured step of `parts` parts (`capture`): part 0's graph (the whole step) and one
    graph that every other part runs (its split launches and barriers). `launch` runs them
    together: part 0 here, part k on pool thread k."""

    def __init__(self, part0, workers, parts: int, barrier: wp.array, claims: wp.array, program: list):
        self.graphs = (part0, workers)
        self.worker_state = _address(workers.apic_state)
        self.barrier, self.claims, self.parts = barrier, claims, parts
        self._flags = barrier.numpy()
        #: split launches and barriers per replay at most (all conditional branches taken)
        self.splits, self.barriers = _count(program)

    def launch(self) -> None:
        with _pool.lock:
            _pool.assign(self)
            wp.capture_launch(self.graphs[0])  # (starts the pool threads' parts first)
        if self._flags[2]:
            bad = " (a pool thread's replay failed)" if _pool.failed(self.parts) else ""
            raise RuntimeError(f"the host threads of a step disagreed (a barrier timed out){bad}")


def capture(device, threads: int, fn):
    """Capture `fn` (the device part of a step) as a graph: ``wp.ScopedCapture`` on CUDA or with
    one thread, else a `ThreadedGraph` of `threads` parts."""
    dev = wp.get_device(device)
    if dev.is_cuda or threads <= 1:
        with wp.ScopedCapture(device=dev) as cap:
            fn()
        return cap.graph
    with _pool.lock:
        return _capture_threaded(dev, threads, fn)


def _capture_threaded(dev, threads: int, fn):
    global _recorder
    _pool.grow(threads, dev)
    barrier = wp.zeros(4, dtype=wp.int32, device=dev)
    rec = _Recorder(threads, barrier, dev)
    _recorder = rec
    try:
        with wp.ScopedCapture(device=dev) as cap:
            wp.launch(signal, dim=1, inputs=[_pool.go, 1, threads, 0, _SYSCALL], device=dev)  # start parts 1..
            rec.claims.zero_()  # (before the first barrier: no part claims rows before it)
            fn()
            rec.barrier(if_needed=True)  # everyone finishes the step together
    finally:
        _recorder = None
    part0 = cap.graph
    with wp.ScopedCapture(device=dev) as cap:
        _replay(rec.program, barrier, threads, dev)
    return ThreadedGraph(part0, cap.graph, threads, barrier, rec.claims, rec.program)


def capture_launch(graph) -> None:
    """Launch a graph from `capture`."""
    if isinstance(graph, ThreadedGraph):
        graph.launch()
    else:
        wp.capture_launch(graph)
