"""Kinematic colliders on frames (solver/contact/colliders.py): contact, momentum exchange, grasp, poses."""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest
import warp as wp

from csm_ros.solver import CommandError, Simulation, scene_params
from csm_ros.solver.commands.interactions import Grip
from csm_ros.solver.contact.colliders import Collider, PoseRefused
from csm_ros.spec.errors import SceneError
from csm_ros.spec.interactions import validate_interaction
from factories import box_scene

DEVICES = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])


def make(size=(0.3, 0.2, 0.2), spacing=0.05, clusters=4, device="cpu", **params):
    scene = box_scene(size=size, spacing=spacing, n_clusters=clusters, params={"solver.device": device, **params})
    return Simulation(scene, scene_params(scene))


def masses(sim):
    return sim.state.topology.particle_mass.numpy()[:sim.state.particle_count].astype(np.float64)


def momentum(sim):
    return (masses(sim)[:, None] * sim.velocities()).sum(0)


@pytest.mark.parametrize("device", DEVICES)
def test_impulse_on_a_collider_equals_the_momentum_the_body_lost(device):
    """A sphere with friction and restitution hits a free body (no gravity, float64): each
    step, the body's momentum change is minus the collider's impulse, to 1e-4 of it; about a
    static collider the same holds for the angular impulse and the body's angular momentum."""
    sim = make(device=device, **{"solver.precision": "float64", "solver.gravity": (0.0, 0.0, 0.0), "solver.substeps": 4})
    ball = Collider("sphere", (0.1,), position=(-0.4, 0.02, 0.01), friction=0.3, restitution=0.2)
    sim.control.add("ball", ball)
    dt = sim.params.solver_dt
    checked = 0
    for _ in range(40):
        t1 = sim.time + dt
        ball.accept_pose((-0.4 + 2.0 * t1, 0.02, 0.01), (0.0, 0.0, 0.0, 1.0), t1)
        p0 = momentum(sim)
        sim.step()
        sim.solver.resolve()  # (on a GPU the step's wrench row arrives later)
        w = sim.solver.collider_stage.wrenches()["ball"]
        dp = momentum(sim) - p0
        j = np.linalg.norm(w.impulse)
        if j > 0.0:  # (touching counts the last substep only)
            assert np.linalg.norm(dp + w.impulse) <= 1e-4 * j
            np.testing.assert_allclose(w.force * dt, w.impulse)
            checked += 1
        else:
            assert np.linalg.norm(dp) < 1e-9
    assert checked >= 3  # the ball touched the body for several steps

    # angular: a tilted static box under a falling, spinning body
    sim = make(**{"solver.precision": "float64", "solver.gravity": (0.0, 0.0, 0.0)})
    q = (0.0, 0.0, math.sin(0.15), math.cos(0.15))
    sim.control.add("ramp", Collider("box", (1.0, 0.2, 1.0), position=(0.1, -0.25, 0.0), orientation=q))
    v = np.zeros((sim.model.particle_capacity, 3))
    x = sim.positions()
    v[:len(x)] = np.cross((0.0, 0.0, 2.0), x) + (0.0, -1.0, 0.0)
    sim.state.particle_qd.assign(v)
    origin = np.array([0.1, -0.25, 0.0])

    def angular():
        return (masses(sim)[:, None] * np.cross(sim.positions() - origin, sim.velocities())).sum(0)
    touched = 0
    for _ in range(20):
        l0 = angular()
        sim.step()
        w = sim.solver.collider_stage.wrenches()["ramp"]
        if w.touching:
            touched += 1
            # (1e-2 only: moving a particle out of the box moves its momentum's arm too)
            assert np.linalg.norm(angular() - l0 + w.angular_impulse) <= 1e-2 * np.linalg.norm(w.angular_impulse)
            # (the local torque is the world torque in the box's frame: same length)
            assert np.linalg.norm(w.torque_local) == pytest.approx(np.linalg.norm(w.torque))
    assert touched >= 3


def mesh_collider(mesh, **kw) -> Collider:
    return Collider("mesh", (), vertices=mesh.vertices, triangles=mesh.faces, **kw)


@pytest.mark.parametrize("shape", ["box", "mesh"])
def test_body_resting_on_a_box_collider_reads_its_weight(shape):
    import trimesh

    sim = make(size=(0.3, 0.1, 0.3))
    table = Collider("box", (1.0, 0.2, 1.0), position=(0.0, -0.2, 0.0)) if shape == "box" else \
        mesh_collider(trimesh.creation.box((1.0, 0.2, 1.0)), position=(0.0, -0.2, 0.0))
    sim.control.add("table", table)
    weight = masses(sim).sum() * 9.81
    forces, counts = [], []
    for i in range(240):
        sim.step()
        if i >= 120:
            w = sim.solver.collider_stage.wrenches()["table"]
            forces.append(w.force)
            counts.append(w.touching)
    f = np.mean(forces, axis=0)
    assert f[1] == pytest.approx(-weight, rel=0.02)  # the body pushes the table down with m g
    assert abs(f[0]) < 0.02 * weight and abs(f[2]) < 0.02 * weight
    assert min(counts) > 0
    assert sim.positions()[:, 1].min() > -0.1 - 1e-3  # on the top face, not in it


def plate(**params):
    return make(size=(0.4, 0.04, 0.4), spacing=0.04, clusters=6, **{"solver.gravity": (0.0, 0.0, 0.0), **params})


def fast_collider(shape, dims):
    if shape == "mesh":
        import trimesh

        return mesh_collider(trimesh.creation.icosphere(2, radius=0.06), position=(0.0, -0.3, 0.0))
    return Collider(shape, dims, position=(0.0, -0.3, 0.0))


@pytest.mark.parametrize("shape,dims", [("sphere", (0.06,)), ("box", (0.12, 0.12, 0.12)), ("mesh", ())])
def test_a_fast_collider_does_not_pass_through_a_thin_plate(shape, dims):
    """At 10 m/s a 6 cm sphere moves 17 cm per step, more than its diameter, through a plate
    of two particle layers: the swept test pushes the plate ahead of it."""
    sim = plate()
    c = fast_collider(shape, dims)
    sim.control.add("fast", c)
    dt = sim.params.solver_dt
    for _ in range(6):
        t1 = sim.time + dt
        c.accept_pose((0.0, -0.3 + 10.0 * t1, 0.0), (0.0, 0.0, 0.0, 1.0), t1)
        sim.step()
    centre = -0.3 + 10.0 * sim.time
    x = sim.positions()
    axis = np.hypot(x[:, 0], x[:, 2]) < 0.03
    assert axis.sum() >= 2
    assert (x[axis, 1] > centre).all(), "plate particles on the path ended up behind the collider"
    sim = plate()
    c = fast_collider(shape, dims)
    sim.control.add("fast", c)
    with pytest.warns(RuntimeWarning, match="per substep"):  # 60 m/s: past what the sweep follows
        for _ in range(2):
            t1 = sim.time + dt
            c.accept_pose((0.0, -0.3 + 60.0 * t1, 0.0), (0.0, 0.0, 0.0, 1.0), t1)
            sim.step()


def fingers(sim, x=-0.3, gap=0.1, grasp=True):
    """Two finger boxes above and below the bar's left end, touching its surface."""
    out = []
    for name, sign in (("top", 1.0), ("bottom", -1.0)):
        c = Collider("box", (0.16, 0.05, 0.2), position=(x, sign * (0.5 * gap + 0.025 - 0.012), 0.0), grasp=grasp)
        sim.control.add(name, c)
        out.append(c)
    return out


def move(sim, colliders, offset, seconds, start=None):
    dt = sim.params.solver_dt
    base = [c.pose_at(sim.time)[0].copy() for c in colliders]
    t0 = sim.time
    report = []
    while sim.time < t0 + seconds - 1e-9:
        t1 = sim.time + dt
        a = min(1.0, (t1 - t0) / seconds)
        for c, b in zip(colliders, base):
            c.accept_pose(b + a * np.asarray(offset), (0.0, 0.0, 0.0, 1.0), t1)
        r = sim.step()
        report.append((r, sim.solver.collider_stage.wrenches()))
    return report


def test_grasped_bar_lifts():
    sim = make(size=(0.8, 0.1, 0.1), spacing=0.04, clusters=8, **{"material.stiffness": 0.5})
    top, bottom = fingers(sim)
    rest = sim.positions().copy()
    move(sim, [top, bottom], (0.0, 0.3, 0.0), 0.5)
    move(sim, [top, bottom], (0.0, 0.0, 0.0), 0.5)
    x = sim.positions()
    held = sim.solver.collider_stage.grasp_slot.numpy()[:len(x)] > 0
    assert held.sum() >= 4
    assert np.median(x[held, 1] - rest[held, 1]) > 0.25  # the held end went up with the fingers
    assert x[:, 1].mean() > -0.5  # the bar hangs from them (free fall: -4.9 m)
    w = sim.solver.collider_stage.wrenches()
    total = w["top"].force + w["bottom"].force
    assert total[1] < -0.3 * masses(sim).sum() * 9.81  # the fingers carry (part of) its weight
    # released: nothing is held; the fingers taken away: it falls
    top.set_grasp(False)
    bottom.set_grasp(False)
    sim.step()
    assert (sim.solver.collider_stage.grasp_slot.numpy()[:len(x)] == 0).all()
    sim.control.remove("top")
    sim.control.remove("bottom")
    for _ in range(30):
        sim.step()
    assert sim.positions()[:, 1].mean() < x[:, 1].mean() - 0.5


def test_grasped_bar_tears_and_the_force_drops():
    """Fingers grasp one end of a bar anchored at the other and pull it at 0.6 m/s: the force
    on them rises, the bar tears, the force drops while they go on pulling the torn piece."""
    scene = box_scene(size=(1.2, 0.2, 0.2), spacing=0.04, n_clusters=16, seed=2, radius=0.22,
                      params={"solver.device": "cpu", "solver.gravity": (0.0, 0.0, 0.0), "fracture.enabled": True,
                              "fracture.toughness": 0.05, "material.stiffness": 0.5, "material.damping": 0.5})
    sim = Simulation(scene, scene_params(scene))
    assert sim.solver.fragment_count == 1
    sim.control.add("anchor", Grip("constraint_plane", np.array([1.0, 0.0, 0.0]), 0.45))
    top, bottom = fingers(sim, x=-0.5, gap=0.2)
    steps = move(sim, [top, bottom], (-0.9, 0.0, 0.0), 1.5)
    pull = np.array([(w["top"].force + w["bottom"].force)[0] for _, w in steps])  # the bar pulls them to +x
    peak = int(np.argmax(pull))
    assert pull[peak] > 10.0 and peak < 30
    assert np.abs(pull[45:85]).mean() < 0.25 * pull[peak]  # torn: the piece follows, nothing holds it back
    assert sim.solver.fragment_count > 1
    x = sim.positions()
    xs = np.sort(x[:, 0])
    assert np.diff(xs).max() > 0.2  # a gap across the bar
    held = sim.solver.collider_stage.grasp_slot.numpy()[:len(x)] > 0
    assert x[held, 0].max() < -1.0 and x[:, 0].max() > 0.5  # the piece went with the fingers, the rest stayed


def test_grasp_toughens_straddling_clusters():
    sim = make(size=(0.8, 0.1, 0.1), spacing=0.04, clusters=8,
               **{"solver.gravity": (0.0, 0.0, 0.0), "fracture.enabled": True, "fracture.toughness": 10.0})
    fingers(sim)
    sim.step()
    scale = sim.state.cluster_toughness_scale.numpy()[:sim.state.cluster_count]
    assert (scale == 10.0).any() and (scale == 1.0).any()


def test_poses_are_validated_and_refusals_counted():
    sim = make()
    c = Collider("capsule", (0.1, 0.05), parent_frame="world", max_future=0.5)
    sim.control.add("link", c)
    sim.step()
    c.accept_pose((0.0, 1.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.1, frame="world")
    cases = [(((float("nan"), 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.2, "world"), "not_finite"),
             (((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 0.0), 0.2, "world"), "bad_orientation"),
             (((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.2, "elbow"), "unknown_frame"),
             (((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 0.05, "world"), "out_of_order"),
             (((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), 5.0, "world"), "future"),
             (((0.0, 0.0, 0.0), (0.0, 0.0, 0.0, 1.0), float("inf"), "world"), "not_finite")]
    for args, reason in cases:
        with pytest.raises(PoseRefused) as exc:
            c.accept_pose(*args)
        assert exc.value.reason == reason
    assert c.refused == {"not_finite": 2, "bad_orientation": 1, "unknown_frame": 1, "out_of_order": 1, "future": 1}
    assert c.accepted == 1
    # the accepted pose is reached at its stamp, interpolated from where the collider was
    np.testing.assert_allclose(c.pose_at(0.1)[0], (0.0, 1.0, 0.0))
    t = sim.time
    np.testing.assert_allclose(c.pose_at(t + 0.5 * (0.1 - t))[0], (0.0, 0.5, 0.0), atol=1e-12)


def test_pose_updates_keep_the_graph_and_set_changes_recapture():
    sim = make(**{"solver.gravity": (0.0, 0.0, 0.0)})
    c = Collider("sphere", (0.05,), position=(0.0, 1.0, 0.0))
    sim.control.add("a", c)
    launches = []
    for i in range(8):
        c.accept_pose((0.0, 1.0 + 0.01 * i, 0.0), (0.0, 0.0, 0.0, 1.0))
        launches.append(sim.step().launch)
    assert launches[-1] == "graph" and launches.count("capture") == 1
    sim.control.add("b", Collider("cylinder", (0.2, 0.05), position=(0.0, 2.0, 0.0)))
    assert sim.step().launch == "eager"


def quat_about_z(angle):
    return (0.0, 0.0, math.sin(0.5 * angle), math.cos(0.5 * angle))


@pytest.mark.parametrize("device", DEVICES)
def test_the_step_moves_each_collider_along_its_track(device):
    """The motion rows the captured step computes on the device (`collider_motion`) hold each
    collider's poses at the step's start and end as the host interpolates them, the velocities
    they imply (or the twist in force), the reach and the box around them; a pose without a
    stamp is reached at the end of the next step, from where the collider was."""
    sim = make(device=device, **{"solver.gravity": (0.0, 0.0, 0.0), "solver.substeps": 2})
    far = (3.0, 3.0, 3.0)
    turning = Collider("box", (0.1, 0.2, 0.3), position=far)
    sliding = Collider("capsule", (0.1, 0.05), position=(-3.0, 3.0, 3.0))
    pushed = Collider("sphere", (0.05,), position=(3.0, -3.0, 3.0))
    for name, c in (("turning", turning), ("sliding", sliding), ("pushed", pushed)):
        sim.control.add(name, c)
    sim.step()
    dt = float(sim.params.solver_dt)
    stage = sim.solver.collider_stage
    for k in range(3):
        t0 = sim.time
        turning.accept_pose(far, quat_about_z(0.3 * (k + 1)), t0 + 2.5 * dt)  # ahead: part of it per step
        sliding.accept_pose((-3.0, 3.0 + 0.01 * (k + 1), 3.0), (0.0, 0.0, 0.0, 1.0))  # unstamped: the next step
        pushed.accept_twist((0.0, 0.0, 0.5), (0.0, 0.0, 0.0), t0)
        expected = [(c.pose_at(t0), c.pose_at(t0 + dt)) for c in (turning, sliding, pushed)]
        sim.step()
        sim.solver.resolve()
        rows = stage.motion.numpy().astype(np.float64)
        for i, ((p0, q0), (p1, q1)) in enumerate(expected):
            if q0 @ q1 < 0.0:
                q1 = -q1
            np.testing.assert_allclose(rows[i, 0:3], p0, atol=1e-6)
            np.testing.assert_allclose(rows[i, 3:7], q0, atol=1e-6)
            np.testing.assert_allclose(rows[i, 7:10], p1, atol=1e-6)
            np.testing.assert_allclose(rows[i, 10:14], q1, atol=1e-6)
        np.testing.assert_allclose(rows[1, 7:10], (-3.0, 3.0 + 0.01 * (k + 1), 3.0), atol=1e-6)
        np.testing.assert_allclose(rows[1, 14:17], (0.0, 0.01 / dt if k == 0 else 0.01 / dt, 0.0), rtol=1e-4)
        spin = rows[0, 17:20]
        angle = 2.0 * math.atan2(rows[0, 12], rows[0, 13]) - 2.0 * math.atan2(rows[0, 5], rows[0, 6])
        np.testing.assert_allclose(spin, (0.0, 0.0, angle / dt), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(rows[2, 14:17], (0.0, 0.0, 0.5), atol=1e-6)  # the twist in force
        assert rows[0, 21] > turning.extent and rows[1, 21] > sliding.extent
        box = rows[stage.capacity]
        assert (box[0:3] < np.array([-3.0, -3.0, 3.0])).all() and (box[3:6] > np.array([3.0, 3.0 + 0.01 * (k + 1), 3.0])).all()
    np.testing.assert_allclose(sliding.pose_at(sim.time)[0], (-3.0, 3.03, 3.0), atol=1e-12)


def test_collider_specs_validate():
    spec = validate_interaction(None, "i", {"type": "collider", "name": "finger", "shape": 1,
                                             "dimensions": [0.1, 0.2, 0.3], "grasp": True}, "-")
    assert spec["shape"] == "box" and spec["orientation"] == (0.0, 0.0, 0.0, 1.0) and spec["grasp"] is True
    for bad, key in [({"shape": "cone", "dimensions": [1, 1]}, "shape"),
                     ({"shape": "sphere", "dimensions": [0.1, 0.2]}, "dimensions"),
                     ({"shape": "sphere", "dimensions": [-0.1]}, "dimensions"),
                     ({"shape": "sphere", "dimensions": [0.1], "orientation": [0, 0, 0, 0]}, "orientation"),
                     ({"shape": "sphere", "dimensions": [0.1], "grasp": "yes"}, "grasp"),
                     ({"shape": "sphere", "dimensions": [0.1], "colour": 1}, "colour"),
                     ({"shape": ["box"], "dimensions": [1, 1, 1]}, "shape"),  # (unhashable: a SceneError too)
                     ({"shape": {"type": "box"}, "dimensions": [1, 1, 1]}, "shape")]:
        with pytest.raises(SceneError, match=key):
            validate_interaction(None, "i", {"type": "collider", **bad}, "-")
    for kind in (["plane"], {"a": 1}, None, 3):  # an interaction type that is not a name
        with pytest.raises(SceneError, match="type"):
            validate_interaction(None, "i", {"type": kind}, "-")
    sim = make()
    name = sim.control.add_spec({"type": "collider", "shape": "sphere", "dimensions": [0.1]})
    assert isinstance(sim.control.get(name), Collider)
    with pytest.raises(CommandError):
        sim.control.add_spec({"type": "collider", "shape": "sphere"})


@pytest.mark.parametrize("device", DEVICES)
def test_collider_benchmark_runs_and_the_colliders_touch(device):
    from csm_ros.bench.colliders import run_colliders

    r = run_colliders("bar", device, count=4, steps=4, warmup=3, block=2)
    assert r["colliders"] == 4 and r["colliders_touching"] == 4 and r["touching_particles"] > 4
    assert r["launch"] == "graph"  # pose updates keep the captured step
    assert r["own_ms"] > 0.0 and r["with_colliders"]["count"] >= 4
    # the colliders' launches replayed alone cost something, and less than the step that holds them
    assert 0.0 < r["graph_colliders_ms"] < r["graph_step_ms"]


def test_mesh_collider_specs(tmp_path):
    import trimesh

    trimesh.creation.icosphere(1, radius=0.1).export(tmp_path / "ball.stl")
    spec = validate_interaction(tmp_path / "scene.yaml", "i", {"type": "collider", "name": "hand", "shape": "mesh",
                                                                "mesh": "ball.stl", "scale": 2.0}, "-")
    assert spec["shape"] == "mesh" and np.abs(spec["vertices"]).max() == pytest.approx(0.2)
    c = sim_collider = make().control
    name = c.add_spec({"type": "collider", "shape": "mesh", "vertices": [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]],
                       "triangles": [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]})
    assert sim_collider.get(name).extent == pytest.approx(1.0)
    open_mesh = trimesh.creation.box((1, 1, 1))
    for bad, key in [({"vertices": open_mesh.vertices.tolist(), "triangles": open_mesh.faces[:-1].tolist()}, "closed"),
                     ({"mesh": "missing.stl"}, "cannot read"),
                     ({"mesh": "ball.stl", "dimensions": [1.0]}, "not for a mesh"),
                     ({}, "needs a mesh file")]:
        with pytest.raises(SceneError, match=key):
            validate_interaction(tmp_path / "scene.yaml", "i", {"type": "collider", "shape": "mesh", **bad}, "-")
    with pytest.raises(SceneError, match="only for shape mesh"):
        validate_interaction(None, "i", {"type": "collider", "shape": "sphere", "dimensions": [0.1], "scale": 2}, "-")


def test_solid_primitive_and_mesh_message_forms():
    """SolidPrimitive type codes (BOX 1, SPHERE 2, CYLINDER 3; CONE 4 and PRISM 5 refused with
    the reason) with dimensions in its order, a shape_msgs/Mesh in its message form, and the
    pose source."""
    def spec(**item):
        return validate_interaction(None, "i", {"type": "collider", "name": "c", **item}, "-")
    assert spec(shape=2, dimensions=[0.1])["shape"] == "sphere"
    cyl = spec(shape=3, dimensions=[0.4, 0.1])  # CYLINDER_HEIGHT, CYLINDER_RADIUS
    assert cyl["shape"] == "cylinder" and cyl["dimensions"] == (0.4, 0.1) and cyl["pose_source"] == "topic"
    for code, name in ((4, "CONE"), (5, "PRISM")):
        with pytest.raises(SceneError, match=f"{name}.*give it as a mesh"):
            spec(shape=code, dimensions=[0.4, 0.1])
    with pytest.raises(SceneError, match="expected one of"):
        spec(shape=7, dimensions=[0.1])
    tetra = spec(shape="mesh", vertices=[{"x": 0, "y": 0, "z": 0}, {"x": 1, "y": 0, "z": 0}, {"x": 0, "y": 1, "z": 0},
                                          {"x": 0, "y": 0, "z": 1}],
                 triangles=[{"vertex_indices": [0, 2, 1]}, {"vertex_indices": [0, 1, 3]},
                            {"vertex_indices": [0, 3, 2]}, {"vertex_indices": [1, 2, 3]}])
    assert tetra["vertices"].shape == (4, 3) and tetra["triangles"].shape == (4, 3)
    with pytest.raises(SceneError, match="vertices"):
        spec(shape="mesh", vertices=[{"x": 0, "y": 0}], triangles=[{"vertex_indices": [0, 0, 0]}])
    assert spec(shape=1, dimensions=[1, 1, 1], pose_source="tf")["pose_source"] == "tf"
    with pytest.raises(SceneError, match="pose_source"):
        spec(shape=1, dimensions=[1, 1, 1], pose_source="odometry")
    sim = make()
    name = sim.control.add_spec({"type": "collider", "shape": 2, "dimensions": [0.1], "pose_source": "tf",
                                 "frame_id": "tool0"})
    c = sim.control.get(name)
    assert c.pose_source == "tf" and c.frame_id == "tool0"


@pytest.mark.parametrize("with_twist", [False, True])
def test_a_twist_sets_the_surface_velocity_the_contacts_see(with_twist):
    """A grasping box that does not move (no pose samples): the particles it holds move with
    the surface velocity, zero from its poses, the twist's while one is in force (linear plus
    angular about its origin)."""
    sim = make(**{"solver.gravity": (0.0, 0.0, 0.0)})
    hand = Collider("box", (0.2, 0.2, 0.4), position=(0.15, 0.0, 0.0), grasp=True)
    sim.control.add("hand", hand)
    lin, ang = np.array([0.3, 0.0, 0.0]), np.array([0.0, 0.0, 0.5])
    if with_twist:
        hand.accept_twist(lin, ang, 0.0)
    for _ in range(3):
        sim.step()
    w = sim.solver.collider_stage.wrenches()["hand"]
    x = sim.positions()
    held = sim.solver.collider_stage.grasp_slot.numpy()[:len(x)] > 0
    assert w.held == held.sum() > 3
    v = sim.velocities()[held]
    expected = (lin + np.cross(ang, x[held] - hand.position)) if with_twist else np.zeros_like(v)
    np.testing.assert_allclose(v, expected, atol=1e-4)
    assert hand.twists_accepted == (1 if with_twist else 0)
