"""Fracture: detection and topology change on the device, events, fragments."""

import numpy as np
import pytest
import warp as wp

from csm_ros.solver import Simulation, scene_params
from csm_ros.solver.topology.splitting import check_topology
from factories import box_scene

wp.init()
DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


def pulled_bar(device, toughness, speed=1.5, plastic=False, size=(1.2, 0.2, 0.2), **extra):
    scene = box_scene(size=size, spacing=0.04, n_clusters=12, seed=2)
    over = {"solver.device": device, "solver.gravity": (0, 0, 0), "fracture.enabled": True,
            "fracture.toughness": toughness, "material.stiffness": 0.5, "material.damping": 0.1, **extra}
    if plastic:
        over.update({"material.yield": 0.05, "material.flow_rate": 0.5})
    sim = Simulation(scene, scene_params(scene, overrides=over))
    x = sim.positions()
    v = np.zeros((sim.model.particle_capacity, 3), np.float32)
    v[: len(x), 0] = np.sign(x[:, 0]) * speed  # the two halves fly apart
    sim.state.particle_qd.assign(v)
    return sim


def run(sim, steps, check=False):
    events = []
    mass0 = sim.state.topology.host().masses.sum()
    for _ in range(steps):
        report = sim.step()
        events += report.fractures
        if check:
            topo = sim.state.topology.host()
            assert check_topology(topo) == []
            assert abs(topo.masses.sum() - mass0) <= 1e-6 * mass0
            assert np.isfinite(sim.positions()).all()
    return events


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("plastic", [False, True], ids=["brittle", "ductile"])
def test_pulled_bar_breaks_into_fragments(device, plastic):
    sim = pulled_bar(device, 0.1, plastic=plastic)
    n0 = sim.particle_count
    events = run(sim, 60, check=True)
    assert len(events) >= 1
    frag = sim.point_fields()["fragment"]
    assert len(np.unique(frag)) >= 2
    assert sim.solver.fragment_count == len(np.unique(frag))
    assert sim.particle_count >= n0 - 50  # cloning adds particles; lonely removal drops few
    ev = events[0]
    assert ev.step >= 1 and ev.time > 0 and ev.stretch > 1.1
    assert abs(np.linalg.norm(ev.normal) - 1) < 1e-6 and abs(ev.normal[0]) > 0.5  # pulled along x
    assert 0 <= ev.cluster < sim.cluster_count and 0 <= ev.new_cluster < sim.cluster_count


@pytest.mark.parametrize("device", DEVICES)
def test_toughness_above_reached_stretch_never_fractures(device):
    sim = pulled_bar(device, 1e6)
    assert run(sim, 60) == []
    assert len(np.unique(sim.point_fields()["fragment"])) == 1


def test_lower_toughness_never_gives_fewer_fractures():
    counts = [len(run(pulled_bar("cpu", tau, speed=1.0), 40)) for tau in (0.6, 0.3, 0.15, 0.08, 0.04)]
    assert counts == sorted(counts), counts
    assert counts[-1] > counts[0]


def test_zero_toughness_shatters_without_nan():
    sim = pulled_bar("cpu", 0.0, **{"fracture.toughness_boost": 0.0})
    events = run(sim, 40, check=True)
    assert len(events) > 5
    topo = sim.state.topology.host()
    sizes = np.diff(topo.cluster_offsets)
    assert sizes.min() >= sim.params.fracture_min_cluster_size
    assert np.isfinite(sim.velocities()).all()


def test_boost_with_infinite_falloff_is_no_boost():
    """A boost that falls off infinitely fast is gone at once: halves split again as without
    one (exp(-inf * 0) is NaN: it kept the new halves from splitting in the step after their
    split)."""
    plain = run(pulled_bar("cpu", 0.05, **{"fracture.toughness_boost": 0.0, "fracture.delay_repeated": False}), 40)
    boosted = run(pulled_bar("cpu", 0.05, **{"fracture.toughness_boost": 5.0,
                                              "fracture.toughness_falloff": float("inf"),
                                              "fracture.delay_repeated": False}), 40)
    assert len(plain) > 3
    assert [(e.step, e.cluster) for e in boosted] == [(e.step, e.cluster) for e in plain]


def test_capacity_exhaustion_is_graceful(monkeypatch):
    from csm_ros.solver.data import model as model_module

    for name in ("CPU_PARTICLE_HEADROOM", "CPU_CLUSTER_HEADROOM"):  # (buffers at the scene's counts)
        monkeypatch.setattr(model_module, name, 1.0)
    sim = pulled_bar("cpu", 0.0)
    sim.model.capacity_cap = 1.02  # almost no head-room for clones
    with pytest.warns(RuntimeWarning, match="fracture buffers") as caught:
        run(sim, 40, check=True)
    assert sim.solver.fracture.exhausted
    assert sum("fracture buffers" in str(w.message) for w in caught) == 1  # warned once, not every step
    run(sim, 5)  # the simulation goes on
    assert np.isfinite(sim.positions()).all()


def test_device_switch_keeps_fractured_state():
    sim = pulled_bar("cpu", 0.1)
    run(sim, 30)
    before = (sim.positions().copy(), sim.point_fields()["fragment"].copy(), sim.cluster_count)
    sim.to_device("cpu")
    after = (sim.positions(), sim.point_fields()["fragment"], sim.cluster_count)
    assert np.array_equal(before[0], after[0]) and np.array_equal(before[1], after[1]) and before[2] == after[2]
    run(sim, 5)


needs_cuda = pytest.mark.skipif(wp.get_cuda_device_count() == 0, reason="needs a CUDA device (run on the GPU machine)")


@needs_cuda
@pytest.mark.parametrize("plastic", [False, True], ids=["brittle", "ductile"])
def test_cpu_and_cuda_give_the_same_fractures(plastic):
    """The same state on cpu and cuda:0 fractures the same clusters in the same steps."""
    runs = {}
    for dev in ("cpu", "cuda:0"):
        sim = pulled_bar(dev, 0.1, plastic=plastic)
        events = run(sim, 40, check=True)
        runs[dev] = (events, sim.positions().copy(), sim.point_fields()["fragment"].copy())
    (ec, xc, fc), (eg, xg, fg) = runs["cpu"], runs["cuda:0"]
    assert len(ec) >= 1
    assert [(e.step, e.cluster, e.new_cluster) for e in ec] == [(e.step, e.cluster, e.new_cluster) for e in eg]
    for a, b in zip(ec, eg):
        np.testing.assert_allclose(a.normal, b.normal, atol=1e-3)
        assert abs(a.stretch - b.stretch) < 1e-4 * a.stretch
    assert xc.shape == xg.shape and np.array_equal(fc, fg)
    # Positions: the GPU sums a cluster's members in a block-wide tree, the CPU serially, so
    # float32 sums differ in the last bits. Plastic flow folds those differences into the rest
    # shapes, so ductile runs drift apart a little more (measured on an H200: at most 3.2e-4 m
    # on 10 of 6144 particles, 40 steps).
    np.testing.assert_allclose(xc, xg, atol=1e-3 if plastic else 1e-4)


@needs_cuda
def test_cpu_cuda_migration_keeps_fractured_state():
    sim = pulled_bar("cpu", 0.1)
    run(sim, 30)
    for dev in ("cuda:0", "cpu"):
        before = (sim.positions().copy(), sim.velocities().copy(), sim.point_fields()["fragment"].copy(),
                  sim.cluster_count, sim.solver.fragment_count)
        sim.to_device(dev)
        assert str(sim.model.device) == dev
        after = (sim.positions(), sim.velocities(), sim.point_fields()["fragment"], sim.cluster_count,
                 sim.solver.fragment_count)
        for a, b in zip(before, after):
            assert np.array_equal(a, b)
        run(sim, 10, check=True)


@pytest.mark.parametrize("device", DEVICES)
def test_cluster_rest_sums_follow_every_upload(device):
    """The per-cluster mass (float64 sum of the stored float32 effective masses) and sum mu q
    that the cluster kernels read are recomputed at every upload, so they match the topology
    after each split; the kernel sums arbitrary (not recentred) offsets right too."""
    import warp as wp

    from csm_ros.solver.kernels.reductions import launch_per_cluster
    from csm_ros.solver.kernels.shape_matching import cluster_rest_sums

    sim = pulled_bar(device, 0.1)
    checked = 0
    for _ in range(30):
        if sim.step().fractures or checked == 0:
            topo, m = sim.state.topology.host(), sim.state.topology
            C = topo.cluster_count
            mu32 = m.member_mass.numpy()[:topo.membership_count].astype(np.float64)  # as stored on the device
            mass = np.add.reduceat(mu32, topo.cluster_offsets[:-1])
            np.testing.assert_allclose(m.cluster_mass64.numpy()[:C], mass, rtol=1e-12)
            assert np.abs(m.cluster_mq.numpy()[:C]).max() < 1e-6 * mass.max()  # recentred: zero up to round-off
            checked += 1
    assert checked >= 3
    rng = np.random.default_rng(2)
    offsets = np.array([0, 5, 5, 300, 1000], np.int32)  # an empty cluster, one of 700 members
    mu = rng.uniform(0.1, 1.0, 1000).astype(np.float32)
    q = rng.normal(size=(1000, 3)).astype(np.float32)
    mass64, mq = wp.zeros(4, dtype=wp.float64, device=device), wp.zeros(4, dtype=wp.vec3d, device=device)
    launch_per_cluster(cluster_rest_sums, 4, device=device,
                       inputs=[wp.array(offsets, dtype=int, device=device), wp.array(mu, dtype=float, device=device),
                               wp.array(q, dtype=wp.vec3, device=device)], outputs=[mass64, mq])
    mu64 = mu.astype(np.float64)
    want_m = np.array([mu64[a:b].sum() for a, b in zip(offsets[:-1], offsets[1:])])
    want_q = np.array([(mu64[a:b, None] * q[a:b]).sum(axis=0) for a, b in zip(offsets[:-1], offsets[1:])])
    np.testing.assert_allclose(mass64.numpy(), want_m, rtol=1e-12)
    np.testing.assert_allclose(mq.numpy(), want_q, rtol=1e-10, atol=1e-12)
