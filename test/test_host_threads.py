"""The CPU step on several host threads (``solver.cpu_threads``, `solver.host_threads`).

Every row of a split pass computes what the one-thread kernel computes for it, with the same
code; the atomics run on several threads raise "nonzero" counters or are the real atomics of
`kernels/atomics.py` where the result does not depend on their order, and passes whose order
matters split into chunks combined in chunk order. So a step's result does not depend on the
thread count, bit for bit: each bundled fracture scene is stepped at 1, 2 and
3 threads, the three simulations in turn (through splits, collisions and the fracture stage, the
pool threads switching between the 2- and 3-part graphs every step), and the states are compared
exactly. The row-range kernels at one thread also reproduce the kernels as written. A threaded
step is recorded once for the pool, whatever the thread count.
"""

import ast
import os
import textwrap

import numpy as np
import pytest
import warp as wp

from csm_ros.bench.scene_source import load_bench_scene
from csm_ros.bench.speed import build_simulation
from csm_ros.solver.step import host_threads
from csm_ros.spec.params import ParamError, SimParams, apply_overrides

#: The bundled scenes with fracture, and steps that take each a few steps past its first split.
FRACTURE_SCENES = {"twisting_bar_fracture": 245, "projectile_plate_brittle": 30, "projectile_plate_ductile": 105,
                   "fracturing_ball": 50, "broken_heart": 70}


@pytest.fixture
def split_small(monkeypatch):
    """Split every pass even in small test scenes (the production thresholds keep small
    launches on one thread)."""
    monkeypatch.setattr(host_threads, "PARTICLES_PER_THREAD", 1)
    monkeypatch.setattr(host_threads, "MIN_ROWS_PER_PART", 64)


def _result(sim, fractures: int) -> dict:
    sim.prepare_step()  # (a growth in the last step drops the graph; the next capture is due)
    graph = sim.solver._graph
    parts = graph.parts if isinstance(graph, host_threads.ThreadedGraph) else 1
    splits = graph.splits if isinstance(graph, host_threads.ThreadedGraph) else 0
    return {"x": sim.positions(), "v": sim.velocities(), "counts": (sim.particle_count, sim.cluster_count),
            "fractures": fractures, "parts": parts, "splits": splits, "graph": graph is not None}


def _run(scene_name: str, steps: int, threads: int, *, row_kernels: bool = True):
    host_threads.ROW_KERNELS = row_kernels
    try:
        scene, _ = load_bench_scene(scene_name)
        sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": threads})
        return _result(sim, sum(len(sim.step().fractures) for _ in range(steps)))
    finally:
        host_threads.ROW_KERNELS = True


def _run_in_turn(scene_name: str, steps: int, threads: tuple) -> dict:
    """One simulation per thread count, stepped in turn (so the pool switches graphs every step)."""
    scene, _ = load_bench_scene(scene_name)
    sims = {t: build_simulation(scene, "cpu", {"solver.cpu_threads": t})[0] for t in threads}
    fractures = dict.fromkeys(threads, 0)
    for _ in range(steps):
        for t, sim in sims.items():
            fractures[t] += len(sim.step().fractures)
    return {t: _result(sim, fractures[t]) for t, sim in sims.items()}


def _same(a, b) -> bool:
    return a["counts"] == b["counts"] and np.array_equal(a["x"], b["x"]) and np.array_equal(a["v"], b["v"])


@pytest.mark.parametrize("scene_name", sorted(FRACTURE_SCENES))
def test_fracture_scene_is_bit_identical_at_1_2_and_3_threads(scene_name, split_small):
    steps = FRACTURE_SCENES[scene_name]
    runs = _run_in_turn(scene_name, steps, (1, 2, 3))
    for t, r in runs.items():
        assert r["graph"] and r["parts"] == t  # replayed as a graph of t parts
    assert runs[3]["splits"] > 10  # the passes really were split
    assert runs[1]["fractures"] > 0  # the fracture stage ran its split passes too
    assert runs[1]["fractures"] == runs[2]["fractures"] == runs[3]["fractures"]
    assert _same(runs[1], runs[2]) and _same(runs[1], runs[3])


def test_threaded_step_is_recorded_once_whatever_the_thread_count(split_small, monkeypatch):
    """Capturing a step of T threads records two graphs (part 0's, and one that every pool
    thread replays) with the same launches at T = 2, 3, 5 and 8: the recording does not grow
    with the thread count. Counted by wrapping ``wp.ScopedCapture`` and ``wp.launch``."""
    scene, _ = load_bench_scene("projectile_plate_brittle")
    sim, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
    for _ in range(3):
        sim.step()
    solver, state, device = sim.solver, sim.state, wp.get_device("cpu")
    host_threads._pool.grow(8, device)  # (a pool thread's own loop is recorded once, when it starts)
    counts = {"captures": 0, "launches": 0}
    real_capture, real_launch = wp.ScopedCapture, wp.launch

    class CountingCapture(real_capture):
        def __enter__(self):
            counts["captures"] += 1
            return super().__enter__()

    def counting_launch(*args, **kwargs):
        counts["launches"] += 1
        return real_launch(*args, **kwargs)

    monkeypatch.setattr(wp, "ScopedCapture", CountingCapture)
    monkeypatch.setattr(wp, "launch", counting_launch)
    recorded = {}
    for t in (1, 2, 3, 5, 8):
        counts.update(captures=0, launches=0)
        graph = host_threads.capture(device, t, lambda: solver._run_device_step(state, None))
        recorded[t] = (counts["captures"], counts["launches"], getattr(graph, "splits", 0))
    assert recorded[1][0] == 1 and recorded[2][0] == 2
    assert recorded[2][2] > 10  # (the step really was split)
    assert recorded[2][1] > recorded[1][1] + recorded[2][2]  # part 0's splits and barriers, then the pool's graph
    assert recorded[3] == recorded[5] == recorded[8] == recorded[2], recorded


def test_row_kernels_reproduce_the_kernels_as_written():
    """One thread through the row-range variants (live rows only, block reductions over one
    lane) ends bit for bit where the kernels launched as written over the capacities do."""
    a = _run("broken_heart", 30, 1, row_kernels=True)
    b = _run("broken_heart", 30, 1, row_kernels=False)
    assert a["fractures"] == b["fractures"] and _same(a, b)


def _rows_loop(source: str) -> str:
    """The rows kernel of a kernel definition (source text), up to its row loop."""
    fn = host_threads._OneLane().visit(ast.parse(textwrap.dedent(source)).body[0])
    rows = host_threads._row_defs(fn)[0]
    return rows[rows.index("def k__rows"):rows.index("if rows_slot_")]


def test_live_bound_follows_the_guard_after_plain_assignments():
    """The rows kernel stops at the bound of a guard ``if row >= BOUND (or ...): return`` (or
    ``row > B``: B + 1) that does not read the row: ``t.active[...]``, a sum of counters, a name
    assigned before it by statements that do not read the row (kept where the bound reads
    them). A statement that reads the row before the guard (a clear of rows past the bound)
    leaves the loop over every row."""
    head = "@wp.kernel\ndef k(t: Members, w: Work):\n    p = wp.tid()\n"
    loop = _rows_loop(head + "    n_live = t.active[PARTICLES] + w.counters[CLONES]\n    other = w.counters[0]\n"
                             "    if p >= n_live or w.flag[p] == 0:\n        return\n    w.flag[p] = other\n")
    assert "n_live = t.active[PARTICLES] + w.counters[CLONES]" in loop and "other" not in loop
    assert "rows_count_ = wp.min(rows_count_, n_live)" in loop
    loop = _rows_loop(head + "    n = w.counters[KEPT]\n    if p > n:\n        return\n    w.flag[p] = 1\n")
    assert "rows_count_ = wp.min(rows_count_, n + 1)" in loop
    loop = _rows_loop(head + "    if p >= wp.max(t.active[CLUSTERS], 1):\n        return\n    w.flag[p] = 1\n")
    assert "rows_count_ = wp.min(rows_count_, wp.max(t.active[CLUSTERS], 1))" in loop
    for unbounded in ("    w.flag[p] = 0\n    if p >= t.active[PARTICLES]:\n        return\n",
                      "    q = p + 1\n    if p >= t.active[PARTICLES]:\n        return\n",
                      "    if p >= t.active[PARTICLES] + p:\n        return\n"):
        assert "wp.min(rows_count_" not in _rows_loop(head + unbounded + "    w.flag[p] = 1\n"), unbounded


def test_cpu_threads_parameter_validation():
    p = SimParams()
    assert p.solver_cpu_threads == 0  # every core
    assert apply_overrides(p, {"solver.cpu_threads": 3}).solver_cpu_threads == 3
    assert apply_overrides(p, {"solver.cpu_threads": 2.0}).solver_cpu_threads == 2
    for bad in (-1, 1025, 1.5, "2", True):
        with pytest.raises(ParamError):
            apply_overrides(p, {"solver.cpu_threads": bad})


def test_default_threads_follow_the_affinity_mask():
    try:
        expected = len(os.sched_getaffinity(0))
    except AttributeError:
        expected = os.cpu_count()
    assert host_threads.default_threads() == expected
    assert host_threads.threads_for(0, 10**9) == expected
    assert host_threads.threads_for(5, 10**9) == 5
    big = 4 * host_threads.PARTICLES_PER_THREAD
    assert host_threads.threads_for(1024, big) == 4  # fewer for a small scene
    assert host_threads.threads_for(8, 2 * host_threads.PARTICLES_PER_THREAD - 1) == 1  # one for a very small one
    assert host_threads.threads_for(8, 10) == 1


def test_cpu_threads_change_at_run_time(split_small):
    """A running simulation switched from 1 to 3 threads and back is captured again with that
    many parts and stays bit-identical to one that never switched."""
    scene, _ = load_bench_scene("projectile_plate_brittle")
    fixed, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
    switched, _ = build_simulation(scene, "cpu", {"solver.cpu_threads": 1})
    parts = []
    for k in range(36):
        if k in (12, 24):
            switched.update_params(**{"solver.cpu_threads": 3 if k == 12 else 1})
        fixed.step()
        switched.step()
        g = switched.solver._graph
        parts.append(g.parts if isinstance(g, host_threads.ThreadedGraph) else (1 if g is not None else 0))
    assert 3 in parts[12:24] and parts[-1] == 1 and 3 not in parts[:12]
    assert np.array_equal(fixed.positions(), switched.positions())
    assert np.array_equal(fixed.velocities(), switched.velocities())


def test_cuda_launch_path_is_the_plain_launch(monkeypatch):
    """On CUDA `host_threads.launch` is ``wp.launch`` / ``wp.launch_tiled`` with the same
    arguments (no row variant, no extra argument); checked by recording the calls."""
    calls = []
    monkeypatch.setattr(wp, "launch", lambda *a, **kw: calls.append(("launch", a, kw)))
    monkeypatch.setattr(wp, "launch_tiled", lambda *a, **kw: calls.append(("tiled", a, kw)))

    class FakeCuda:
        is_cpu, is_cuda = False, True

    monkeypatch.setattr(host_threads.wp, "get_device", lambda d=None: FakeCuda())
    from csm_ros.solver.kernels import health, shape_matching
    host_threads.launch(health.flag_nonfinite, dim=7, inputs=[1, 2, 3], outputs=[4], device="cuda:0")
    host_threads.launch(shape_matching.match_clusters, [5], inputs=[1], outputs=[2], device="cuda:0", block_dim=128)
    assert calls[0][0] == "launch" and calls[0][1] == (health.flag_nonfinite,)
    assert calls[0][2]["dim"] == 7 and calls[0][2]["inputs"] == [1, 2, 3] and calls[0][2]["outputs"] == [4]
    assert calls[1][0] == "tiled" and calls[1][2]["block_dim"] == 128 and calls[1][2]["dim"] == [5]


def test_kernels_with_atomics_or_tiles_are_not_split():
    from csm_ros.solver.kernels import particle_grid, scan, strain_limit
    assert not host_threads.row_kernel(particle_grid.count_particles).splittable  # atomic slots
    assert host_threads.row_kernel(strain_limit.strain_limit_iteration).splittable  # a "nonzero" counter only
    assert host_threads.row_kernel(scan._scan_one_pass) is None  # tile scan: launched as written


def test_kernels_with_real_atomics_split_and_chunk_kernels_split_from_two_rows():
    """Real atomics (`kernels/atomics.py`, native functions) do not keep a kernel on one thread;
    a kernel of `CHUNK_KERNELS` (one chunk of rows a row) splits from 2 rows, one row a claim."""
    from csm_ros.solver.kernels import collision, particle_grid, pieces, scan
    for kernel in (particle_grid.key_particles, pieces.link_hook):
        rk = host_threads.row_kernel(kernel)
        assert rk.splittable and rk.min_rows() == host_threads.MIN_ROWS_PER_PART
    for kernel in (particle_grid.count_first_cells, particle_grid.place_first_cells, scan._scan_chunk_sums,
                   scan._scan_chunks, collision.fragment_runs, pieces.piece_sizes_by_chunk):
        rk = host_threads.row_kernel(kernel)
        assert kernel.key.split(".")[-1] in host_threads.CHUNK_KERNELS
        assert rk.splittable and rk.per_block and rk.min_rows() == 2
    assert not host_threads.row_kernel(pieces.piece_sizes).splittable  # (CUDA's: Warp's atomic_add)
