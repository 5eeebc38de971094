"""The virtual depth camera and the surface selection (`csm_ros/solver/sensors`), on every device.

Depth: a ball made of many small particle spheres, seen from a known distance, gives the analytic
image of the ball (silhouette to one pixel, depth to 1 %); the kernel agrees with the NumPy
oracle that tests every ray against every sphere; the depth is that of the sphere surface, not
of its centre; a rotated camera sees what its pose says. Surface: on a box the interior
particles are not selected and every face is; after a split the faces of the cut are.
"""

import math

import numpy as np
import pytest
import warp as wp

from csm_ros.solver.oracles.depth import depth_image, sphere_depth_image
from csm_ros.solver.sensors.depth import CameraSpec, DepthCamera, quaternion_matrix, render_depth

from factories import box_scene

wp.init()
DEVICES = ["cpu"] + [f"cuda:{i}" for i in range(wp.get_cuda_device_count())]
PRECISIONS = ("float32", "float64")

#: Looking along the simulation frame's -z, image y down = simulation -y (`sensors/depth.py`).
LOOK_MINUS_Z = (1.0, 0.0, 0.0, 0.0)


def fibonacci_sphere(n: int, radius: float) -> np.ndarray:
    k = np.arange(n) + 0.5
    phi = np.arccos(1 - 2 * k / n)
    theta = math.pi * (1 + 5 ** 0.5) * k
    return radius * np.stack([np.cos(theta) * np.sin(phi), np.sin(theta) * np.sin(phi), np.cos(phi)], -1)


def _oracle(points, radius, spec):
    return depth_image(points, radius, spec.world_to_optical(), spec.position, spec.fx, spec.fy, spec.cx, spec.cy,
                       spec.width, spec.height, spec.near, spec.far)


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", PRECISIONS)
def test_ball_of_particles_matches_the_analytic_sphere(device, precision):
    """A ball of radius 0.3 m (particle spheres of 0.05 m on a sphere of 0.25 m) 2 m in front
    of the camera: the image is the analytic sphere's to one pixel at the silhouette, 1 % depth."""
    distance, inner, r = 2.0, 0.25, 0.05
    outer = inner + r
    centre = np.array([0.1, -0.05, -distance])
    points = centre + fibonacci_sphere(3000, inner)
    spec = CameraSpec(width=96, height=72, fx=120.0, fy=110.0, cx=47.5, cy=35.5, position=(0.0, 0.0, 0.0),
                      orientation=LOOK_MINUS_Z, near=0.1, far=10.0)
    got = render_depth(points, r, spec, device=device, precision=precision).depth
    want = sphere_depth_image(centre, outer, spec.world_to_optical(), spec.position, spec.fx, spec.fy, spec.cx,
                              spec.cy, spec.width, spec.height)
    assert got.dtype == np.float32 and got.shape == (72, 96)
    hit, inside = np.isfinite(got), np.isfinite(want)
    assert 400 < inside.sum() < 72 * 96 / 2  # the ball fills a good part of the image, not all of it
    # silhouette: every disagreeing pixel is within one pixel of the analytic silhouette's edge
    edge = np.zeros_like(inside)
    for dj, di in ((0, 1), (0, -1), (1, 0), (-1, 0), (1, 1), (1, -1), (-1, 1), (-1, -1)):
        edge |= inside != np.roll(np.roll(inside, dj, 0), di, 1)
    assert not np.any((hit != inside) & ~edge)
    # and the pixel count of the silhouette agrees to a one-pixel ring
    ring = edge.sum() / 2
    assert abs(int(hit.sum()) - int(inside.sum())) <= ring
    both = hit & inside
    rel = np.abs(got[both] - want[both]) / want[both]
    assert rel.max() < 0.01
    assert np.median(rel) < 0.002  # the bumps of the particle spheres are small


@pytest.mark.parametrize("device", DEVICES)
@pytest.mark.parametrize("precision", PRECISIONS)
def test_kernel_matches_the_oracle(device, precision):
    rng = np.random.default_rng(3)
    points = rng.uniform(-0.6, 0.6, (400, 3)) + np.array([0.0, 0.0, 2.5])
    radius = rng.uniform(0.02, 0.08, 400)
    q = (0.0, 0.0, 0.0, 1.0)  # identity: the optical frame is the simulation frame (looking along +z)
    spec = CameraSpec(width=64, height=48, fx=60.0, fy=60.0, cx=31.5, cy=23.5, position=(0.0, 0.0, 0.0),
                      orientation=q, near=0.2, far=2.6)  # far cuts the deepest spheres
    got = render_depth(points, radius, spec, device=device, precision=precision, organized=True)
    want = _oracle(points, radius, spec)
    same_mask = np.isfinite(got.depth) == np.isfinite(want)
    assert same_mask.mean() > 0.995  # (float32 grazing rays may differ at a silhouette pixel or two)
    both = np.isfinite(got.depth) & np.isfinite(want)
    close = np.abs(got.depth[both] - want[both]) < (1e-6 if precision == "float64" else 1e-4)
    assert close.mean() > 0.995
    assert np.all(np.nan_to_num(got.depth, nan=spec.near) <= spec.far + 1e-6)
    # the organized cloud: z is the depth, x and y on the pixel's ray, NaN where empty
    pts = got.points
    assert pts.shape == (48, 64, 3) and np.all(np.isnan(pts[~np.isfinite(got.depth)]))
    jj, ii = np.mgrid[0:48, 0:64]
    z = got.depth
    assert np.allclose(pts[..., 2][both], z[both])
    assert np.allclose(pts[..., 0][both], ((ii - spec.cx) / spec.fx * z)[both], atol=1e-5)
    assert np.allclose(pts[..., 1][both], ((jj - spec.cy) / spec.fy * z)[both], atol=1e-5)


@pytest.mark.parametrize("device", DEVICES)
def test_depth_is_the_sphere_surface_and_the_pose_is_honoured(device):
    """One sphere of radius 0.5 m, 3 m away on the simulation's +x axis; a camera at the origin
    turned to look along +x (optical z = +x, x right = -y... a rotation about z then x): the
    centre pixel reads 2.5 m (surface), not 3 m (centre), and the sphere appears at the image
    centre; from behind (looking along -x) nothing is seen."""
    # optical axes in the simulation frame: z_c = +x, x_c = -y, y_c = -z (right-handed)
    rot = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # columns x_c, y_c, z_c
    q = _quat(rot)
    assert np.allclose(quaternion_matrix(q), rot)
    spec = CameraSpec(width=41, height=31, fx=40.0, fy=40.0, cx=20.0, cy=15.0, position=(0.0, 0.0, 0.0),
                      orientation=q, near=0.1, far=20.0)
    got = render_depth(np.array([[3.0, 0.0, 0.0]]), 0.5, spec, device=device).depth
    assert got[15, 20] == pytest.approx(2.5, rel=1e-5)
    assert np.isfinite(got).sum() > 50 and np.all(np.nanmin(got) >= 2.5 - 1e-5)
    moved = render_depth(np.array([[3.0, 0.0, 0.5]]), 0.2, spec, device=device).depth  # +z is image up
    j, i = np.unravel_index(np.nanargmin(moved), moved.shape)
    assert i == 20 and j < 15
    behind = CameraSpec(**{**spec.__dict__, "orientation": _quat(rot @ np.diag([-1.0, 1.0, -1.0]))})
    assert np.all(np.isnan(render_depth(np.array([[3.0, 0.0, 0.0]]), 0.5, behind, device=device).depth))


def _quat(rot: np.ndarray) -> tuple:
    """(x, y, z, w) of a proper rotation matrix (w > 0 case and the general one)."""
    w = math.sqrt(max(0.0, 1 + np.trace(rot))) / 2
    if w > 1e-6:
        return ((rot[2, 1] - rot[1, 2]) / (4 * w), (rot[0, 2] - rot[2, 0]) / (4 * w), (rot[1, 0] - rot[0, 1]) / (4 * w), w)
    i = int(np.argmax(np.diag(rot)))
    j, k = (i + 1) % 3, (i + 2) % 3
    s = math.sqrt(1 + rot[i, i] - rot[j, j] - rot[k, k]) * 2
    q = [0.0, 0.0, 0.0, (rot[k, j] - rot[j, k]) / s]
    q[i], q[j], q[k] = s / 4, (rot[j, i] + rot[i, j]) / s, (rot[k, i] + rot[i, k]) / s
    return tuple(q)


def test_camera_spec_refuses_bad_values():
    for bad, words in (({"near": 2.0, "far": 1.0}, "near"), ({"fx": 0.0}, "focal"), ({"width": 0}, "size"),
                       ({"orientation": (0.0, 0.0, 0.0, 0.0)}, "quaternion")):
        with pytest.raises(ValueError, match=words):
            CameraSpec(**bad)


@pytest.mark.parametrize("device", DEVICES)
def test_depth_camera_follows_a_simulation(device):
    """The camera renders a Simulation's particles (their collision radius), only the live rows."""
    from csm_ros.solver import Simulation, scene_params
    scene = box_scene(size=(0.4, 0.4, 0.4), spacing=0.05, jitter=0.0)
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": device, "solver.gravity": (0.0, 0.0, 0.0)}))
    spec = CameraSpec(width=64, height=48, fx=50.0, fy=50.0, cx=32.0, cy=24.0, position=(0.0, 0.0, 2.0),
                      orientation=LOOK_MINUS_Z, near=0.1, far=10.0)
    cam = DepthCamera(spec)
    cam.begin(sim)
    depth = cam.finish().depth
    r = float(sim.state.topology.particle_radius.numpy()[0])
    # the box's front face is at z = 0.2: the centre pixel's ray meets the sphere of the face's
    # centre particle head-on, r in front of it; no pixel sees anything nearer
    assert depth[24, 32] == pytest.approx(2.0 - 0.2 - r, abs=1e-4)
    assert np.nanmin(depth) >= 2.0 - 0.2 - r - 1e-4
    want = _oracle(sim.positions(), r, spec)
    assert (np.isfinite(depth) == np.isfinite(want)).mean() > 0.995


# -- surface selection ----------------------------------------------------------------------------
def _brute_surface(rest, fragment, spacing):
    """The rule of `kernels/surface.py` by brute force (every pair, in chunks of rows)."""
    from csm_ros.solver.sensors.surface import MIN_NEIGHBOURS, OFFSET, REACH
    out = np.zeros(len(rest), bool)
    for a in range(0, len(rest), 256):
        d = rest[None, :, :] - rest[a:a + 256, None, :]
        near = ((d ** 2).sum(-1) <= (REACH * spacing) ** 2) & (fragment[None, :] == fragment[a:a + 256, None])
        near[np.arange(near.shape[0]), np.arange(a, a + near.shape[0])] = False
        count = near.sum(1)
        offset = np.linalg.norm(np.einsum("ij,ijk->ik", near.astype(np.float64), d), axis=1)
        out[a:a + 256] = (count < MIN_NEIGHBOURS) | (offset > OFFSET * spacing * count)
    return out


@pytest.mark.parametrize("device", DEVICES)
def test_surface_of_a_box_and_after_a_split(device):
    from csm_ros.solver import Simulation, scene_params
    from csm_ros.solver.sensors.surface import SurfaceSelector
    spacing = 0.05
    scene = box_scene(size=(0.5, 0.3, 0.3), spacing=spacing, jitter=0.0)
    sim = Simulation(scene, scene_params(scene, overrides={"solver.device": device}))
    sel = SurfaceSelector()
    n = sim.particle_count
    flags = sel.flags(sim).numpy()[:n].astype(bool)
    rest = sim.state.topology.rest_positions.numpy()[:n].astype(np.float64)
    lo, hi = rest.min(0), rest.max(0)
    layer = np.round(np.minimum(rest - lo, hi - rest) / spacing).astype(int).min(1)  # 0: on a face
    assert np.all(flags[layer == 0])  # every face particle
    assert not np.any(flags[layer >= 2])  # no interior one
    assert np.sum(flags[layer == 1]) <= 8  # of the layer below the faces at most its 8 corners
    assert sel.computations == 1
    sel.flags(sim)
    assert sel.computations == 1  # nothing changed: not computed again
    # a split between the lattice planes x - lo = 0.25 and 0.30: the two new faces appear
    x = rest[:, 0] - lo[0]
    frag = (x > 0.275).astype(np.int32)
    fragment = sim.state.particle_fragment
    fragment.assign(np.concatenate([frag, fragment.numpy()[n:]]))
    sim.solver.fragment_count = 2
    flags2 = sel.flags(sim).numpy()[:n].astype(bool)
    assert sel.computations == 2
    cut = np.isclose(x, 0.25, atol=1e-6) | np.isclose(x, 0.30, atol=1e-6)
    assert np.all(flags2[cut]) and not np.any(flags[cut & (layer >= 2)])
    layer2 = np.minimum(layer, np.round(np.minimum(np.abs(x - 0.25), np.abs(x - 0.30)) / spacing).astype(int))
    assert not np.any(flags2[layer2 >= 2])
    assert np.array_equal(flags2, _brute_surface(rest, frag, spacing))


def test_bench_sensors_smoke(tmp_path):
    """`csm_bench sensors` on a small box: every variant timed, the camera sees the body, the
    surface cloud is a part of the particles."""
    import json

    from csm_ros.bench import cli
    path = tmp_path / "box.yaml"
    path.write_text("name: box\nparams:\n    solver.gravity: [0.0, 0.0, 0.0]\nbodies:\n  - name: box\n"
                    "    shape: {type: box, size: [0.4, 0.3, 0.3]}\n    spacing: 0.05\n    mass: 0.01\n"
                    "    clustering: {n_clusters: 4, neighbor_radius: 0.25}\n")
    out = tmp_path / "r.json"
    assert cli.main(["sensors", "--scene", str(path), "--device", "cpu", "--width", "40", "--height", "30",
                     "--rounds", "2", "--block", "2", "--warmup", "1", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert set(r["stats"]) == {"step", "camera", "surface_flags", "cloud_all", "cloud_surface"}
    for s in r["stats"].values():
        assert s["count"] == 4 and 0 < s["median_ms"] <= s["max_ms"]
    assert r["pixels_hit"] > 0 and 0 < r["surface_points"] < r["particles"]


@pytest.mark.parametrize("device", DEVICES)
def test_surface_after_a_real_fracture(device):
    """A bar pulled apart (the fracture test's set-up): after it breaks, the selection is
    computed again, equals the rule on the new fragments, and the particles it adds lie at the
    crack (near a fracture event along the bar), not elsewhere."""
    from csm_ros.solver.contact.collisions import body_spacing
    from csm_ros.solver.sensors.surface import SurfaceSelector
    from test_fracture import pulled_bar
    sim = pulled_bar(device, 0.1, size=(1.2, 0.44, 0.44))  # thick enough to have an inside
    sel = SurfaceSelector()
    n0 = sim.particle_count
    before = sel.flags(sim).numpy()[:n0].astype(bool)
    events = []
    for _ in range(60):
        events += sim.step().fractures
        if sim.solver.fragment_count >= 2:
            break
    assert sim.solver.fragment_count >= 2 and events
    n = sim.particle_count
    after = sel.flags(sim).numpy()[:n].astype(bool)
    assert sel.computations == 2
    rest = sim.state.topology.rest_positions.numpy()[:n].astype(np.float64)
    frag = sim.state.particle_fragment.numpy()[:n]
    spacing = body_spacing(sim.scene.bodies[0].positions)
    assert np.array_equal(after, _brute_surface(rest, frag, spacing))
    # particles that kept their row (no cloning before them) and became surface: at the crack
    m = min(n0, n)
    new = np.flatnonzero(after[:m] & ~before[:m])
    assert len(new) >= 10
    cracks = np.array([e.location[0] for e in events])
    near = np.min(np.abs(rest[new, 0][:, None] - cracks[None, :]), axis=1) < 0.25
    assert near.mean() > 0.8
