"""The reference_2016 profile against the 2016 reference code's own runs (csm_bench conformance).

Short windows of the runs in ../shared/reference/runs (positions are compared only before the
first topology change; fracture is chaotic and is compared statistically by the benchmark, not
here). Skipped when the reference data is absent.
"""

from __future__ import annotations

import functools
import os
import sys

import numpy as np
import pytest
import warp as wp

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csm_ros.bench import conformance as cf  # noqa: E402
from csm_ros.spec.params import ParamError, SimParams, apply_overrides  # noqa: E402


def _runs():
    root = cf.runs_dir()
    if root is None:
        pytest.skip("reference runs not found (../shared/reference/runs beside the reference scenes, or "
                    "CSM_REFERENCE_DIR): they ship with the CI workspace only")
    return root


def _worst(root, name, profile, frames, precision="float32"):
    r = cf.run_conformance_one(root, name, profile=profile, device="cpu", frames=frames, precision=precision)
    expected = [f for f in cf.load_run(root, name)["frames"] if 0 < f <= frames]
    assert sorted(f for f in r["errors"] if f > 0) == sorted(expected)  # all matched: no topology change
    return max(r["errors"][f] for f in expected), r


# (run, precision, frames, bound on the worst relative RMS error of the reference_2016 profile).
# float32: measured 3.5e-7, 6.5e-7 (impact at frame 42, squash) and 6e-6 (float32 round-off
# grows in this plastic scene, 2.1e-4 at frame 60: a start perturbed by 3e-8 m grows alike).
# float64: measured 6.6e-9, 6.8e-9 and 2.1e-8 (the float32 rounding of the stored reference
# positions). brokenHeart through frame 61, the last before its first split. ballDrop: at the
# end of frame 50 a cluster lies flat on the plane (det F = +-1e-30), and whether its goal is a
# rotation or a reflection is the round-off of its A_pq; float64 follows the reference through
# it to frame 300 (2.0e-8) since A_pq is summed with the reference's arithmetic
# (`shape_matching.centred_frame`; before: 3.5e-4 from frame 51), float32 through frame 50 only
# (here it follows to frame 300, 4.8e-6, but its outcome there may differ by CPU).
@pytest.mark.parametrize("name, precision, frames, bound", [
    ("cubeTwistPlastic", "float32", 300, 1e-5),
    ("ballDrop", "float32", 50, 1e-5),
    ("brokenHeart", "float32", 30, 1e-4),
    ("cubeTwistPlastic", "float64", 300, 1e-7),
    ("brokenHeart", "float64", 61, 1e-7),
    ("ballDrop", "float64", 300, 1e-7),
])
def test_reference_profile_follows_the_reference_run(name, precision, frames, bound):
    root = _runs()
    worst, r = _worst(root, name, "reference_2016", frames, precision)
    assert worst <= bound, r["errors"]


def test_reference_profile_in_float64_splits_first_when_the_reference_does():
    """brokenHeart's first topology change (the reference's: frame 62) within +-2 frames."""
    root = _runs()
    r = cf.run_conformance_one(root, "brokenHeart", profile="reference_2016", device="cpu", frames=65,
                               precision="float64")
    assert r["reference"]["first_change"] == 62
    assert r["ours"]["first_change"] is not None and abs(r["ours"]["first_change"] - 62) <= 2


def test_csm_profile_differs_from_the_reference_run():
    """The switch does something: this project's step is farther from the reference's."""
    root = _runs()
    ours, _ = _worst(root, "cubeTwistPlastic", "csm", 20)
    ref, _ = _worst(root, "cubeTwistPlastic", "reference_2016", 20)
    assert ours > 100 * ref


def test_change_stats_from_counts():
    counts = {0: (10, 2), 1: (10, 2), 2: (12, 3), 3: (12, 3), 120: (15, 4)}
    s = cf.change_stats(counts)
    assert s["first_change"] == 2 and s["change_frames"] == 2
    assert (s["particles_120"], s["clusters_120"]) == (15, 4) and s["particles_300"] is None
    assert cf.change_stats(counts, [7])["first_change"] == 7


def test_relative_rms():
    a = np.zeros((4, 3))
    b = np.zeros((4, 3))
    b[:, 0] = 2.0
    assert cf.relative_rms(a, b, 4.0) == pytest.approx(0.5)


def test_profile_parameter():
    assert SimParams().solver_profile == "csm"
    assert apply_overrides(SimParams(), {"solver.profile": "reference_2016"}).solver_profile == "reference_2016"
    with pytest.raises(ParamError):
        apply_overrides(SimParams(), {"solver.profile": "reference"})


def test_conformance_without_runs(monkeypatch, tmp_path):
    monkeypatch.setenv("CSM_REFERENCE_DIR", str(tmp_path / "nowhere"))
    r = cf.run_conformance(profiles=["csm"], device="cpu", frames=5)
    assert not r["available"] and "runs" in r["message"]
    assert cf.conformance_text(r).startswith("#")


# ------------------------------------------------------------------ profile switches (no data)

def _bar(profile, interactions, **over):
    from factories import box_scene

    from csm_ros.solver import Simulation, scene_params

    scene = box_scene(size=(1.0, 0.2, 0.2), spacing=0.05, n_clusters=8, seed=1)
    scene.interactions = list(interactions)
    params = {"solver.device": "cpu", "solver.gravity": (0.0, -9.81, 0.0), "material.stiffness": 0.5,
              "solver.profile": profile, **over}
    return Simulation(scene, scene_params(scene, overrides=params))


@pytest.mark.parametrize("profile", ["csm", "reference_2016"])
def test_grip_timing(profile):
    """csm moves a grip in the step that sets its velocity; the reference sets it at the end of
    the step, so its grip stands still in the first step and lags one step behind after."""
    sim = _bar(profile, [{"type": "moving_plane", "name": "grip", "normal": (1.0, 0, 0), "offset": 0.35,
                          "velocity": 0.3}], **{"solver.constraint_iterations": 0})
    rest = sim.state.topology.rest_positions.numpy()[: sim.particle_count]
    mask = rest[:, 0] > 0.35
    x0 = sim.positions()
    steps = 10
    for _ in range(steps):
        sim.step()
    moved = (sim.positions() - x0)[mask, 0]
    lag = 1 if profile == "reference_2016" else 0
    np.testing.assert_allclose(moved, 0.3 * (steps - lag) / 60.0, atol=1e-5)


@pytest.mark.parametrize("profile", ["csm", "reference_2016"])
def test_moving_plane_release_after_lifetime(profile):
    """csm releases a moving plane's particles after its lifetime; the reference keeps them
    kinematic: they coast with their last velocity (no gravity)."""
    sim = _bar(profile, [{"type": "moving_plane", "name": "grip", "normal": (1.0, 0, 0), "offset": 0.35,
                          "velocity": 0.3, "lifetime": 0.1}], **{"solver.constraint_iterations": 0})
    rest = sim.state.topology.rest_positions.numpy()[: sim.particle_count]
    mask = rest[:, 0] > 0.35
    for _ in range(20):
        sim.step()
    flags = sim.state.particle_flags.numpy()[: sim.particle_count][mask] & 1
    v = sim.velocities()[mask]
    if profile == "reference_2016":
        assert flags.all()
        np.testing.assert_allclose(v, np.tile([0.3, 0.0, 0.0], (mask.sum(), 1)), atol=1e-5)
    else:
        assert not flags.any()
        assert v[:, 1].mean() < -0.5  # falling


#: Reference-run excerpts kept with the tests (frames 0 and 30 of runs not shipped in
#: ../shared/reference/runs, made with ../shared/tools/refcpp; the scene files still come from
#: ../shared).
FIXTURE_RUNS = os.path.join(os.path.dirname(os.path.abspath(__file__)), "data", "reference_runs")


def test_reference_profile_proxies_have_the_radius_of_the_final_clustering_attempt():
    """cubeBendPlastic's clustering fails at h = 0.15 and succeeds at 1.25 h (the reference's
    too): the self-collision proxies take the radius that made the clusters, not the spec's.
    At 0.15 one particle is left uncorrected in frame 29 where the reference pushes it out of a
    proxy sphere (1.6e-5 of the diagonal, all others below 4e-8)."""
    from pathlib import Path

    from csm_ros.bench.scene_source import SceneUnavailable

    root = Path(FIXTURE_RUNS)
    ref = cf.load_run(root, "cubeBendPlastic")
    try:
        scene, params, _ = cf.conformance_scene("cubeBendPlastic", None, "reference_2016", "cpu", "float64")
    except SceneUnavailable as exc:
        pytest.skip(f"reference scenes not found ({exc}): they ship with the CI workspace only")
    spec_radius = scene.bodies[0].clustering.neighbor_radius
    assert ref["clusters"].neighbor_radius == pytest.approx(1.25 * spec_radius)  # read from the summary

    from csm_ros.solver import Simulation

    own = Simulation(scene, params)  # our own clustering retries like the reference's
    assert own.model.body_cluster_radius[0] == pytest.approx(1.25 * spec_radius)

    sim = Simulation(*cf.conformance_scene("cubeBendPlastic", ref["clusters"], "reference_2016", "cpu",
                                           "float64")[:2])
    x0 = ref["frames"][0].astype(np.float64)
    diag = float(np.linalg.norm(x0.max(axis=0) - x0.min(axis=0)))
    for _ in range(30):
        sim.step()
    assert sim.particle_count == len(x0)
    dist = np.linalg.norm(sim.positions() - ref["frames"][30].astype(np.float64), axis=1) / diag
    assert np.sqrt(np.mean(dist ** 2)) <= 1e-7
    assert dist.max() <= 1e-6, int(np.argmax(dist))  # every particle, the one pushed in frame 29 included


@functools.lru_cache(maxsize=None)
def _fracturing_ball(precision: str, frames: int = 100):
    """(reference run, our particle and cluster counts after frames 1..`frames`) of the
    reference_2016 profile on fracturingBall with the reference's clusters."""
    from pathlib import Path

    from csm_ros.bench.scene_source import SceneUnavailable
    from csm_ros.solver import Simulation

    ref = cf.load_run(Path(FIXTURE_RUNS), "fracturingBall")
    try:
        scene, params, _ = cf.conformance_scene("fracturingBall", ref["clusters"], "reference_2016", "cpu", precision)
    except SceneUnavailable as exc:
        pytest.skip(f"reference scenes not found ({exc}): they ship with the CI workspace only")
    sim = Simulation(scene, params)
    counts = [(r.particle_count, r.cluster_count) for r in (sim.step() for _ in range(frames))]
    return ref, counts


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_reference_profile_tests_outliers_before_the_contacts(precision):
    """fracturingBall hits the plane at frame 44: the reference tests its outliers before its
    obstacle pass and clones one particle (frame 45, in each of 10 runs from perturbed starts);
    tested after the plane's push, the members it moved onto the plane made 31 clones in
    frames 44-47. Before the first split (frame 90) no change is a tie of round-off."""
    ref, counts = _fracturing_ball(precision)
    n0 = len(ref["frames"][0])
    assert ref["changes"][0] == 45 and ref["counts"][60][0] == n0 + 1
    first = next(f for f, (n, _) in enumerate(counts, 1) if n != n0)
    assert abs(first - 45) <= 2, counts[:60]
    assert counts[59][0] - n0 <= 3, counts[:60]


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_reference_profile_splits_every_candidate_of_a_step(precision):
    """After the first crack (frame 90) the reference splits two clusters sharing particles in
    frame 91 (in each of its 10 perturbed runs: 5419 particles and 35 clusters at 91, 5480 and
    37 at 100). One split per set of conflicting candidates, the other waiting for the next
    step, made that second split a step late (5350 particles at 91 in ascending order, 5361
    in decreasing order and 35 clusters at 100); split in turn within the step, in ascending
    excess as the reference, the counts stay within 0.5 % and a cluster of the reference's."""
    ref, counts = _fracturing_ball(precision)
    for frame in (91, 100):
        particles, clusters = ref["counts"][frame]
        ours = counts[frame - 1]
        assert abs(ours[1] - clusters) <= 1, (frame, counts[88:])
        assert abs(ours[0] - particles) <= 0.005 * particles, (frame, counts[88:])


def test_spread_of_the_reference_runs_and_the_verdict(tmp_path):
    """`load_spread` reads refDump outputs (frames.csv, summary.txt), leaves out a run that ended
    early; `spread_verdict` counts our runs inside the reference's range."""
    def dump(name, rows, changes):
        d = tmp_path / "ball" / name
        d.mkdir(parents=True)
        (d / "frames.csv").write_text("frame,ms,particles,clusters,finite,maxAbsPos,maxSpeed\n" +
                                      "".join(f"{f},1,{p},{c},1,1,1\n" for f, p, c in rows))
        (d / "summary.txt").write_text("".join(f"HL change frame={f} particles 1->2 clusters 1->1 ms=1\n" for f in changes))
    dump("s0", [(1, 10, 2), (2, 12, 3), (300, 14, 4)], [2])
    dump("s1", [(1, 10, 2), (3, 12, 3), (300, 16, 5)], [3])
    dump("s2", [(1, 10, 2), (200, 12, 3)], [100])  # ended before frame 300
    theirs, notes = cf.load_spread(tmp_path, "ball", 300)
    assert [t["first_change"] for t in theirs] == [2, 3] and len(notes) == 1 and "s2" in notes[0]
    ours = [{"first_change": 5, "particles_300": 15, "clusters_300": 4},   # inside (3 + 2 frames)
            {"first_change": 6, "particles_300": 17, "clusters_300": 5}]   # late, too many particles
    v = cf.spread_verdict(ours, theirs)
    assert v["first_change"] == [2, 3] and v["particles_300"] == [14, 16] and v["clusters_300"] == [4, 5]
    assert (v["first_change_inside"], v["particles_300_inside"], v["clusters_300_inside"]) == (1, 1, 2)
    assert v["particles_300_median"] == 16 and not v["inside"]  # (the late first change)
    assert cf.spread_verdict(ours[:1], theirs)["inside"]
    late = [dict(o, first_change=3) for o in ours] + [{"first_change": 3, "particles_300": 20, "clusters_300": 9}]
    assert not cf.spread_verdict(late, theirs)["inside"]  # median 17 particles: above their 16
    assert cf.spread_verdict(late[:2], theirs)["inside"]  # median 16
    none = [{"first_change": None, "particles_300": 10, "clusters_300": 2}]
    assert cf.spread_verdict(none, none)["inside"] and not cf.spread_verdict(ours[:1], none)["inside"]


def _fixture_simulation(name: str, precision: str = "float64", device: str = "cpu"):
    """(reference run excerpt `name` of FIXTURE_RUNS, a reference_2016 `Simulation` of its scene
    with its clusters on `device`); skips when the reference scenes are absent."""
    from pathlib import Path

    from csm_ros.bench.scene_source import SceneUnavailable
    from csm_ros.solver import Simulation

    ref = cf.load_run(Path(FIXTURE_RUNS), name)
    try:
        scene, params, _ = cf.conformance_scene(name, ref["clusters"], "reference_2016", device, precision)
    except SceneUnavailable as exc:
        pytest.skip(f"reference scenes not found ({exc}): they ship with the CI workspace only")
    return ref, Simulation(scene, params)


def test_reference_profile_splits_a_clique_of_candidates_in_one_step():
    """cubeSplitter, frame 31: six candidates that all share particles; the reference splits
    them one after another in that step (34 -> 40 clusters, in each of its 10 perturbed runs).
    Each further round must test the rows it inherited (the clones made by the earlier rounds
    and the compacted clusters): reading the positions copied before the first round by their
    old indices, three of the six failed their re-test and waited for later steps (37, 38, 39
    clusters at frames 31-33)."""
    ref, sim = _fixture_simulation("cubeSplitter")
    counts = [(r.particle_count, r.cluster_count) for r in (sim.step() for _ in range(32))]
    assert ref["counts"][31][1] - ref["counts"][30][1] == 6
    particles, clusters = ref["counts"][32]
    assert abs(counts[31][1] - clusters) <= 1, counts[24:]
    assert abs(counts[31][0] - particles) <= 0.03 * particles, counts[24:]


@pytest.mark.parametrize("device", ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else []))
def test_reference_profile_self_collides_split_halves_as_the_reference(device):
    """cubeSplitter: the first splits (frames 26-30) are followed in frame 31 by six splits in
    one step; the reference's ten perturbed runs all make 8252 particles there (clones of the
    crack), and the same counts to frame 40. Its self-collision acts after the step's splits,
    on the new halves: their proxies are cut by the split plane (through the old rest centre
    of mass, each half on its own side), the halves never collide with each other, and a clone
    keeps its parent's id, so the clusters of a crack's two sides stay neighbours. With the
    halves left out of the self-collision and the splits made after it, the split of frame 30
    came a step late and frame 31 made 8150 particles (-1.2 %); the counts now stay within
    0.1 % of the reference's at every frame to 40 (on CUDA too, whose block sums round
    otherwise: the reference's ten runs agree, this is no tie)."""
    ref, sim = _fixture_simulation("cubeSplitter", device=device)
    n0 = sim.particle_count
    for frame in range(1, 41):
        r = sim.step()
        particles, clusters = ref["counts"][frame]
        assert abs(r.particle_count - particles) <= 0.001 * particles, (frame, r.particle_count, particles)
        assert abs(r.cluster_count - clusters) <= 1, (frame, r.cluster_count, clusters)
        if frame == 26:  # the first split: 30 -> 31 clusters
            host = sim.state.to_host()
            t = sim.state.topology.host()
            halves = [c for c in range(t.cluster_count) if host["cluster_sibling"][c] >= 0]
            assert len(halves) == 2 and host["cluster_sibling"][halves[0]] == halves[1]
            assert host["cluster_sibling"][halves[1]] == halves[0]
            lineage = host["particle_lineage"]
            assert lineage.max() < n0 and len(np.unique(lineage)) == n0  # every clone keeps a parent's id
            planes = host["cluster_proxy_planes"]
            assert [int(host["cluster_proxy_plane_count"][c]) for c in halves] == [1, 1]
            (n_a, d_a), (n_b, d_b) = [(planes[c][0, :3], planes[c][0, 3]) for c in halves]
            np.testing.assert_allclose(n_a, -n_b, atol=1e-12)
            assert abs(d_a + d_b) <= 1e-12 and abs(np.linalg.norm(n_a) - 1.0) <= 1e-12
            # each half's rest centre of mass on its own (inner) side, the old one on the plane
            rest = [np.average(t.rest_positions[t.member_particle[t.cluster_offsets[c]:t.cluster_offsets[c + 1]]],
                               axis=0, weights=t.member_mass[t.cluster_offsets[c]:t.cluster_offsets[c + 1]])
                    for c in halves]
            mass = [t.member_mass[t.cluster_offsets[c]:t.cluster_offsets[c + 1]].sum() for c in halves]
            old = (mass[0] * rest[0] + mass[1] * rest[1]) / (mass[0] + mass[1])
            assert n_a @ rest[0] + d_a < 0.0 and n_b @ rest[1] + d_b < 0.0
            assert abs(n_a @ old + d_a) <= 1e-9
            np.testing.assert_allclose(host["cluster_proxy_centre"][halves[0]], host["cluster_proxy_centre"][halves[1]])


def test_reference_profile_follows_the_reference_through_the_splits_of_a_bent_bar():
    """cubeBendAndBreak (a bar bent by tilting planes, no plastic flow): 8 topology changes by
    frame 210 (splits at 108-205, two of them in frame 181, a cull in 210), and the reference's
    ten perturbed runs agree on every count. The positions at frame 210 are the reference's to
    round-off, matched particle to nearest particle (clones are numbered differently). With
    the split normal's column sign of our SVD instead of the reference's, the other half kept
    the cluster's index, the self-collision took its pairs in another order from the split of
    frame 200, and positions parted in frame 202 (7e-4 m, 1.8e-3 m by frame 205)."""
    ref, sim = _fixture_simulation("cubeBendAndBreak")
    x0 = ref["frames"][0].astype(np.float64)
    diag = float(np.linalg.norm(x0.max(axis=0) - x0.min(axis=0)))
    for frame in range(1, 211):
        r = sim.step()
        particles, clusters = ref["counts"][frame]
        assert abs(r.particle_count - particles) <= 0.001 * particles, (frame, r.particle_count, particles)
        assert abs(r.cluster_count - clusters) <= 1, (frame, r.cluster_count, clusters)
    x, y = sim.positions(), ref["frames"][210].astype(np.float64)
    assert len(x) == len(y)
    nearest = np.array([np.sqrt(((y - p) ** 2).sum(axis=1).min()) for p in x]) / diag
    assert nearest.max() <= 1e-6, (nearest.max(), int(nearest.argmax()))


#: (F^e, the first column of V of Eigen 3.4's JacobiSVD of it), computed with Eigen. The first
#: three are matrices whose V1 is not "largest entry positive" (`reference_right_vectors`).
EIGEN_V1 = [
    ([[1.002388, -0.11258, -0.089977], [-0.413572, 0.757946, 0.496217], [-0.20137, -0.316228, 1.101198]],
     [0.6423142427, -0.210207541024, -0.737051696506]),
    ([[0.857785, 0.154356, -0.039621], [-0.116644, 0.898256, -0.389915], [-0.433159, 0.238294, 0.942629]],
     [0.64188038764, 0.101694968655, -0.760031381795]),
    ([[0.751814, -0.091376, -0.308067], [-0.386858, 0.985547, 0.264862], [-0.458812, 0.001052, 0.805013]],
     [-0.651952766839, 0.505709493565, 0.564991591025]),
    ([[1.000369, 0.089624, -0.082241], [-0.267178, 0.863599, -0.297494], [0.018043, 0.402065, 0.852338]],
     [0.853480218206, -0.513390730972, -0.089450961335]),
    ([[0.813858, 0.146953, 0.107066], [0.031624, 0.72086, -0.008776], [0.208591, -0.403264, 0.862715]],
     [0.392899867745, -0.53315520245, 0.749249774125]),
    ([[0.429633, -0.386861, -0.552521], [-0.070527, 0.619766, 0.081379], [0.047025, -0.056079, 0.244972]],
     [-0.420749996727, 0.71110411475, 0.56329421996]),
]


@pytest.mark.parametrize("device", ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else []))
def test_split_normal_has_the_sign_of_the_reference_svd(device):
    """The reference splits along V1 of Eigen's Jacobi SVD, and its sign decides which half keeps
    the cluster's index (and so the order of the self-collision pairs: fracturingBall's split of
    cluster 37 in frame 141 kept the other half with "largest entry positive").
    `linalg.jacobi_right_vectors` gives Eigen's V, signs included."""
    from csm_ros.solver.data.precision import DOUBLE

    k = DOUBLE.kernels("linalg")

    @wp.kernel
    def first_columns(a: wp.array(dtype=wp.mat33d), out: wp.array(dtype=wp.vec3d)):
        i = wp.tid()
        v = k.jacobi_right_vectors(a[i])
        out[i] = wp.vec3d(v[0, 0], v[1, 0], v[2, 0])

    a = wp.array(np.array([m for m, _ in EIGEN_V1]), dtype=wp.mat33d, device=device)
    out = wp.zeros(len(EIGEN_V1), dtype=wp.vec3d, device=device)
    wp.launch(first_columns, dim=len(EIGEN_V1), inputs=[a], outputs=[out], device=device)
    np.testing.assert_allclose(out.numpy(), np.array([v for _, v in EIGEN_V1]), atol=1e-9)
