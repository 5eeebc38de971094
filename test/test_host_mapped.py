"""Host memory the step's kernels read and write directly (solver/step/mapped.py), on each
device, mapped and (on CUDA) through the copy fallback; and the colliders that use it."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from csm_ros.solver.step import mapped
from csm_ros.solver.step.mapped import HostMapped
from test_colliders import DEVICES, make

CUDA = [d for d in DEVICES if d.startswith("cuda")]


@wp.kernel
def _double_slot(src: wp.array3d(dtype=wp.float64), counter: wp.array(dtype=int), dst: wp.array3d(dtype=wp.float64)):
    i, j = wp.tid()
    s = counter[0] % src.shape[0]
    dst[s, i, j] = wp.float64(2.0) * src[s, i, j] + wp.float64(s)


CASES = [(d, "mapped") for d in DEVICES] + [(d, "copied") for d in CUDA]


@pytest.mark.parametrize("device, path", CASES)
def test_a_kernel_reads_the_hosts_slot_and_the_host_reads_the_kernels(device, path, monkeypatch):
    """The host writes slot k, a kernel doubles it into slot k of another ring (k from a device
    counter), the host reads it after the work completed; the other slots stay untouched.
    'copied' forces the copy fallback of a CUDA device that does not map pinned memory."""
    if path == "copied":
        monkeypatch.setattr(mapped, "host_memory_mapped", lambda device: False)
    src = HostMapped((5, 3, 4), wp.float64, device)
    dst = HostMapped((5, 3, 4), wp.float64, device)
    assert src.mapped == (path == "mapped" and (not device.startswith("cuda") or mapped.host_memory_mapped(device)))
    counter = wp.zeros(1, dtype=int, device=device)
    rng = np.random.default_rng(3)
    for step in (0, 1, 7):
        values = rng.normal(size=(3, 4))
        src.view[step % 5] = values
        src.upload(step)
        counter.fill_(step)
        wp.launch(_double_slot, dim=(3, 4), inputs=[src.device_array, counter], outputs=[dst.device_array],
                  device=device)
        dst.download()
        wp.synchronize_device(device)
        np.testing.assert_array_equal(dst.view[step % 5], 2.0 * values + step % 5)
    untouched = [s for s in range(5) if s not in (0, 1, 2)]
    assert not dst.view[untouched].any()


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device (the mapped and copied paths differ only there)")
@pytest.mark.parametrize("device", CUDA or ["cuda:0"])
def test_colliders_give_the_same_wrenches_through_mapped_and_copied_rows(device, monkeypatch):
    """A pressed box collider moving over a body: the wrench rows of 12 steps are the same
    (float64 sums, to round-off of the atomic order) whether the sample and wrench rows lie in
    mapped host memory or are copied."""
    if not mapped.host_memory_mapped(device):
        pytest.skip(f"{device} does not map pinned host memory: only the copy path runs there")

    def run():
        sim = make(device=device, **{"solver.gravity": (0.0, 0.0, 0.0), "solver.precision": "float64"})
        top = sim.positions()[:, 1].max()
        from csm_ros.solver.contact.colliders import Collider

        c = Collider("box", (0.1, 0.1, 0.1), position=(0.0, top + 0.04, 0.0))
        sim.control.add("hand", c)
        out = []
        for k in range(12):
            t = sim.time + float(sim.params.solver_dt)
            c.accept_pose((0.01 * k, top + 0.04, 0.0), (0.0, 0.0, 0.0, 1.0), t)
            sim.step()
            sim.solver.resolve()
            w = sim.solver.collider_stage.wrenches()["hand"]
            out.append(np.concatenate([w.impulse, w.angular_impulse, [w.touching]]))
        return np.array(out)

    direct = run()
    monkeypatch.setattr(mapped, "host_memory_mapped", lambda device: False)
    copied = run()
    assert direct[:, 6].sum() > 0  # (it touched)
    np.testing.assert_allclose(direct, copied, rtol=1e-9, atol=1e-12)
