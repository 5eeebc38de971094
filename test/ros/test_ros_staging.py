"""Device-to-host staging of the published arrays, on every available device (no ROS graph).

On CUDA the host buffers are pinned and the copies asynchronous; the values must equal the
solver's own host read-out, also after fracture grows the particle count and after a device
switch.
"""

import numpy as np
import pytest
import warp as wp

from csm_ros.ros.staging import PointStaging
from scene_files import write_tiny_scene

wp.init()
DEVICES = ["cpu"] + [f"cuda:{i}" for i in range(wp.get_cuda_device_count())]


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    from csm_ros.scenes import load_scene
    return load_scene(str(write_tiny_scene(tmp_path_factory.mktemp("s") / "tiny.yaml")))


def make_sim(scene, device):
    from csm_ros.solver import Simulation, scene_params
    return Simulation(scene, scene_params(scene, overrides={"solver.device": device}))


def check_equal(sim, host):
    np.testing.assert_array_equal(host["positions"], sim.positions())
    fields = sim.point_fields()
    for k in ("fragment", "cluster", "strain"):
        np.testing.assert_array_equal(host[k], fields[k])


@pytest.mark.parametrize("device", DEVICES)
def test_staging_matches_solver_readout(scene, device):
    sim = make_sim(scene, device)
    staging = PointStaging()
    for _ in range(3):
        sim.step()
    staging.begin(sim)
    host = staging.finish()
    assert host["positions"].shape == (sim.particle_count, 3) and host["positions"].dtype == np.float32
    assert host["fragment"].dtype == np.int32 and host["strain"].dtype == np.float32
    check_equal(sim, host)
    if device.startswith("cuda"):
        assert all(a.pinned for a in staging._host.values())
    # fracture grows the particle count: the buffers follow
    n0 = sim.particle_count
    sim.control.add_impulse((0.5, 0.0, 0.0), 0.45, (5.0, 0.0, 0.0))
    grew = False
    for _ in range(20):
        sim.step()
        staging.begin(sim)
        host = staging.finish()
        grew |= len(host["positions"]) != n0
        check_equal(sim, host)  # every step: the staged copy follows the live count
    assert grew and sim.particle_count > n0, "the impulse did not fracture the bar: nothing tested"


@pytest.mark.parametrize("device", DEVICES)
def test_finish_without_begin(device):
    with pytest.raises(RuntimeError):
        PointStaging().finish()


@pytest.mark.parametrize("target", DEVICES)
def test_device_switch_keeps_state(scene, target):
    """1 step on the CPU, switch to `target`, 2 more: the same as 3 steps without a switch."""
    ref = make_sim(scene, "cpu")
    for _ in range(3):
        ref.step()
    sim = make_sim(scene, "cpu")
    sim.step()
    sim.to_device(target)
    assert sim.device == target
    sim.step()
    sim.step()
    assert sim.step_count == 3 and sim.time == pytest.approx(ref.time)
    tol = 0.0 if target == "cpu" else 1e-4
    np.testing.assert_allclose(sim.positions(), ref.positions(), atol=tol)


@pytest.mark.parametrize("precision", ["float32", "float64"])
@pytest.mark.parametrize("device", DEVICES)
def test_device_packed_cloud_is_byte_for_byte_the_fields_cloud(scene, device, precision):
    """The cloud packed on the device (`CloudStaging`, one copy) has exactly the bytes of the
    per-field packing (`points_to_cloud` of the solver's read-out), before and after fracture
    changes the particle count, with negative fragment or cluster ids too."""
    from std_msgs.msg import Header

    from csm_ros.ros.pointcloud import FRAGMENT_PALETTE, POINT_DTYPE, packed_points_to_cloud, points_to_cloud
    from csm_ros.ros.staging import CloudStaging
    from csm_ros.solver import Simulation, scene_params

    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": device, "solver.precision": precision}))
    staging = CloudStaging(FRAGMENT_PALETTE)
    header = Header(frame_id="world")
    sim.control.add_impulse((0.5, 0.0, 0.0), 0.45, (5.0, 0.0, 0.0))
    counts = set()
    reused = None  # one message filled again every step, as the node does
    for k in range(12):
        sim.step()
        if k == 6:  # fragment ids as the palette index must take them: also negative ones
            f = sim.state.particle_fragment.numpy()
            f[: 3] = (-1, -13, 25)
            sim.state.particle_fragment.assign(f)
        staging.begin(sim)
        data = staging.finish()
        n = sim.particle_count
        assert len(data) == n * POINT_DTYPE.itemsize
        fields = sim.point_fields()
        want = points_to_cloud(header, sim.positions().astype(np.float32), fields["fragment"], fields["cluster"],
                               fields["strain"].astype(np.float32))
        got = packed_points_to_cloud(header, data, n)
        assert bytes(got.data) == bytes(want.data)
        reused_before = reused
        reused = packed_points_to_cloud(header, data, n, out=reused)
        assert reused_before is None or reused is reused_before
        assert bytes(reused.data) == bytes(want.data) and reused.width == n and reused.row_step == want.row_step
        assert [(f.name, f.offset, f.datatype, f.count) for f in got.fields] == \
               [(f.name, f.offset, f.datatype, f.count) for f in want.fields]
        assert (got.width, got.point_step, got.row_step, got.is_bigendian, got.is_dense) == \
               (want.width, want.point_step, want.row_step, want.is_bigendian, want.is_dense)
        counts.add(n)
    assert len(counts) > 1, "the impulse did not fracture the bar: the count never changed"
    # a smaller cloud into the same message after a larger one: the buffer shrinks to it
    small = packed_points_to_cloud(header, data[: 5 * POINT_DTYPE.itemsize], 5, out=reused)
    assert small is reused and bytes(small.data) == bytes(data[: 5 * POINT_DTYPE.itemsize]) and small.width == 5
    with pytest.raises(ValueError):
        packed_points_to_cloud(header, data[:10], 5, out=reused)
    if device.startswith("cuda"):
        assert staging._host.pinned
    with pytest.raises(RuntimeError):
        CloudStaging(FRAGMENT_PALETTE).finish()
