"""Explicit-clusters files (csm_ros.scenes.cluster_file): exact round trip and validation."""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csm_ros.scenes import ClusterSet, SceneError  # noqa: E402
from csm_ros.scenes.cluster_file import read_cluster_file, write_cluster_file  # noqa: E402


def _random_clusters(n_particles=200, n_clusters=17, seed=0) -> ClusterSet:
    rng = np.random.default_rng(seed)
    members = [rng.choice(n_particles, size=rng.integers(1, 30), replace=False) for _ in range(n_clusters)]
    members.append(np.arange(n_particles))  # cover everybody
    offsets = np.concatenate([[0], np.cumsum([len(m) for m in members])]).astype(np.int64)
    particles = np.concatenate(members).astype(np.int64)
    # awkward floats: subnormal-ish, huge, many digits
    weights = np.exp(rng.normal(0, 20, len(particles))) + np.nextafter(0.0, 1.0)
    weights[:3] = [1.0 / 3.0, 1e-300, 1.7976931348623157e308]
    return ClusterSet(offsets=offsets, particles=particles, weights=weights)


@pytest.mark.parametrize("name", ["c.txt", "c.clusters", "c.json"])
def test_round_trip_is_bit_exact(tmp_path, name):
    cs = _random_clusters()
    path = write_cluster_file(tmp_path / name, cs, particle_count=200)
    back = read_cluster_file(path, 200)
    assert np.array_equal(back.offsets, cs.offsets)
    assert np.array_equal(back.particles, cs.particles)
    assert back.weights.tobytes() == cs.weights.tobytes()
    assert back.cluster_count == cs.cluster_count


def test_hand_written_text_file(tmp_path):
    path = tmp_path / "hand.txt"
    path.write_text("# made by hand\n\ncsm_clusters 1\ncluster 2\n0 1.0\n1 0.5  # comment\ncluster 1\n2 3\n")
    cs = read_cluster_file(path, 3)
    assert cs.offsets.tolist() == [0, 2, 3]
    assert cs.particles.tolist() == [0, 1, 2]
    assert cs.weights.tolist() == [1.0, 0.5, 3.0]


def _text(tmp_path, body: str, header="csm_clusters 1\n"):
    path = tmp_path / "bad.txt"
    path.write_text(header + body)
    return path


@pytest.mark.parametrize("body, n, key, reason", [
    ("cluster 2\n0 1.0\n5 1.0\n", 3, "cluster 0 (line 2)", "out of range"),
    ("cluster 1\n-1 1.0\n", 3, "cluster 0 (line 2)", "out of range"),
    ("cluster 3\n0 1.0\n1 1.0\n2 0.0\n", 3, "cluster 0 (line 2)", "> 0"),
    ("cluster 3\n0 1.0\n1 -2\n2 1\n", 3, "cluster 0 (line 2)", "> 0"),
    ("cluster 3\n0 1.0\n1 nan\n2 1\n", 3, "cluster 0 (line 2)", "finite"),
    ("cluster 3\n0 1.0\n1 inf\n2 1\n", 3, "cluster 0 (line 2)", "finite"),
    ("cluster 3\n0 1\n1 1\n2 1\ncluster 0\n", 3, "cluster 1 (line 6)", "empty"),
    ("cluster 3\n0 1\n1 1\n1 1\n", 2, "cluster 0 (line 2)", "twice"),
    ("cluster 2\n0 1\n1 1\n", 3, "clusters", "in no cluster"),
    ("cluster 3\n0 1\n1 1\n", 2, "cluster 0 (line 2)", "file ends"),
    ("cluster 2\n0 x\n1 1\n", 2, "cluster 0 (line 3)", "expected a number"),
    ("cluster 2\n0.5 1\n1 1\n", 2, "cluster 0 (line 3)", "expected an integer"),
    ("clutter 2\n", 2, "cluster 0 (line 2)", "expected 'cluster"),
    ("", 2, "clusters", "no cluster"),
])
def test_text_validation_errors(tmp_path, body, n, key, reason):
    path = _text(tmp_path, body)
    with pytest.raises(SceneError) as info:
        read_cluster_file(path, n)
    assert str(info.value).startswith(f"{path}: {key}: ")
    assert reason in str(info.value)


def test_header_and_count_checks(tmp_path):
    with pytest.raises(SceneError, match="header"):
        read_cluster_file(_text(tmp_path, "cluster 1\n0 1\n", header=""), 1)
    path = _text(tmp_path, "cluster 1\n0 1\n", header="csm_clusters 1\nparticles 5\n")
    with pytest.raises(SceneError, match=r"bad.txt: particles: file was written for 5"):
        read_cluster_file(path, 1)
    with pytest.raises(SceneError, match=r"missing.txt: \(file\): cannot read"):
        read_cluster_file(tmp_path / "missing.txt", 1)


@pytest.mark.parametrize("doc, key", [
    ('{"clusters": [{"particles": [0, 1], "weights": [1.0]}]}', "clusters[0]"),
    ('{"clusters": [{"particles": [0, 1], "weights": [1.0, -1]}]}', "clusters[0]"),
    ('{"clusters": [{"particles": [0, true], "weights": [1.0, 1]}]}', "clusters[0].particles"),
    ('{"clusters": [{"particles": [], "weights": []}]}', "clusters[0]"),
    ('{"clusters": [], "extra": 1}', "extra"),
    ('{"clusters": 3}', "clusters"),
    ('[1, 2]', "(file)"),
    ('{"clusters": [', "(file)"),
])
def test_json_validation_errors(tmp_path, doc, key):
    path = tmp_path / "bad.json"
    path.write_text(doc)
    with pytest.raises(SceneError) as info:
        read_cluster_file(path, 2)
    assert str(info.value).startswith(f"{path}: {key}: ")
