"""The exclusive scan of `kernels/scan.py` against NumPy's cumulative sum: every size class
around the chunk boundaries (CUDA blocks, the CPU's split chunks), every method, repeated scans on one scanner (the one-pass scan
leaves its scratch zeroed for the next), a scan of a prefix, of a live count held on the device
(or a sum of such counts), inside a captured graph."""

import os
import subprocess
import sys

import numpy as np
import pytest
import warp as wp

from csm_ros.solver.kernels.scan import SCAN_BLOCK, SCAN_CHUNK, Scanner

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
SIZES = [1, 2, SCAN_BLOCK - 1, SCAN_BLOCK, SCAN_BLOCK + 1, 3 * SCAN_BLOCK, 3 * SCAN_BLOCK + 7, int(SCAN_CHUNK) - 1,
         int(SCAN_CHUNK), int(SCAN_CHUNK) + 1, 2 * int(SCAN_CHUNK) + 1, 20000]


def expected(values):
    return np.concatenate([[0], np.cumsum(values)[:-1]]).astype(np.int64)


def methods(device):
    return ["one_pass"] if wp.get_device(device).is_cuda else ["serial", "split", "one_pass"]


@pytest.mark.parametrize("device", DEVICES)
def test_scan_matches_cumsum_at_every_size(device):
    rng = np.random.default_rng(3)
    for method in methods(device):
        scanner = Scanner(max(SIZES), device)
        total = wp.zeros(4, dtype=int, device=device)
        for n in SIZES:
            for high in (2, 50):  # mostly zeros and ones, and larger values
                v = rng.integers(0, high, n).astype(np.int32)
                values = wp.array(v, dtype=int, device=device)
                out = wp.full(n, -7, dtype=int, device=device)
                scanner.exclusive_scan(values, out, total, 2, method=method)
                np.testing.assert_array_equal(out.numpy(), expected(v), err_msg=f"{method} n={n}")
                assert int(total.numpy()[2]) == int(v.sum()), (method, n)
                assert not total.numpy()[[0, 1, 3]].any()  # only the named slot is written
        if scanner._status is not None:  # the one-pass scan leaves its scratch as it found it
            assert not scanner._status.numpy().any() and not scanner._tickets.numpy().any()


@pytest.mark.parametrize("device", DEVICES)
def test_scan_of_a_prefix_leaves_the_rest(device):
    rng = np.random.default_rng(4)
    n, count = 3 * SCAN_BLOCK + 5, 2 * SCAN_BLOCK + 1
    v = rng.integers(0, 9, n).astype(np.int32)
    for method in methods(device):
        out = wp.full(n, -1, dtype=int, device=device)
        total = wp.zeros(1, dtype=int, device=device)
        Scanner(n, device).exclusive_scan(wp.array(v, dtype=int, device=device), out, total, 0, count=count,
                                          method=method)
        got = out.numpy()
        np.testing.assert_array_equal(got[:count], expected(v[:count]))
        assert (got[count:] == -1).all()
        assert int(total.numpy()[0]) == int(v[:count].sum())
    with pytest.raises(ValueError, match="capacity"):
        Scanner(4, device).exclusive_scan(wp.zeros(5, dtype=int, device=device), out, total, 0)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("slots", [2, (0, 2), (0, 1, 2)])
def test_scan_of_a_live_count_follows_the_device_value(device, slots):
    """`live=(array, slot)`: the scan covers the first ``min(count, array[slot])`` elements, read
    on the device when it runs, so one capture follows a count that changes between replays;
    the rest of `out` is left as it was, the total is the live elements' sum. With up to three
    slots the count is their sum (a live count plus the rows a pass appended after it)."""
    rng = np.random.default_rng(6)
    n = 3 * SCAN_BLOCK + 9
    fixed = (5, 2, 0)  # (live[0], live[1]; live[2] is the count that changes)
    add = sum(fixed[k] for k in ((slots,) if isinstance(slots, int) else slots) if k < 2)
    for method in methods(device):
        scanner = Scanner(n, device)
        values = wp.zeros(n, dtype=int, device=device)
        out = wp.zeros(n, dtype=int, device=device)
        total = wp.zeros(2, dtype=int, device=device)
        live = wp.zeros(3, dtype=int, device=device)
        scanner.exclusive_scan(values, out, total, 1, live=(live, slots), method=method)  # (loads the module)
        with wp.ScopedCapture(device=device) as capture:
            scanner.exclusive_scan(values, out, total, 1, live=(live, slots), method=method)
        for count in (0, 1, SCAN_BLOCK, SCAN_BLOCK + 1, 2 * SCAN_BLOCK + 7, n, n + 50):
            v = rng.integers(0, 9, n).astype(np.int32)
            values.assign(v)
            out.fill_(-1)
            live.assign(np.array([fixed[0], fixed[1], count], np.int32))
            wp.capture_launch(capture.graph)
            m = min(count + add, n)
            got = out.numpy()
            np.testing.assert_array_equal(got[:m], expected(v[:m])[:m], err_msg=f"{method} live={count}")
            assert (got[m:] == -1).all()
            assert int(total.numpy()[1]) == int(v[:m].sum())
    for bad in ((0, 1, 2, 0), (), (-1,)):
        with pytest.raises(ValueError, match="slots"):
            scanner.exclusive_scan(values, out, total, 0, live=(live, bad))


@pytest.mark.parametrize("device", DEVICES)
def test_scan_replays_in_a_captured_graph(device):
    """Captured once and replayed over new values: each replay is a fresh, correct scan."""
    n = 2 * SCAN_BLOCK + 3
    scanner = Scanner(n, device)
    values = wp.zeros(n, dtype=int, device=device)
    out = wp.zeros(n, dtype=int, device=device)
    total = wp.zeros(1, dtype=int, device=device)
    scanner.exclusive_scan(values, out, total, 0)  # (loads the module before the capture)
    with wp.ScopedCapture(device=device) as capture:
        scanner.exclusive_scan(values, out, total, 0)
    rng = np.random.default_rng(5)
    for _ in range(3):
        v = rng.integers(0, 4, n).astype(np.int32)
        values.assign(v)
        wp.capture_launch(capture.graph)
        np.testing.assert_array_equal(out.numpy(), expected(v))
        assert int(total.numpy()[0]) == int(v.sum())


@pytest.mark.skipif(os.environ.get("CSM_CPU_BLOCKS") == "1", reason="already the multi-lane run")
def test_one_pass_scan_with_multi_lane_cpu_blocks():
    """With real CPU thread blocks the one-pass kernel scans chunks of `SCAN_BLOCK` lanes, as
    on CUDA: the chunk boundaries and the look-back over chunk totals, without a GPU."""
    env = dict(os.environ, CSM_CPU_BLOCKS="1")
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-k", "cpu",
                        "test/test_scan.py"], cwd=REPO, env=env, capture_output=True, text=True, timeout=900)
    tail = (r.stdout + r.stderr)[-3000:]
    assert r.returncode == 0, tail
    assert " passed" in tail and "failed" not in tail, tail
