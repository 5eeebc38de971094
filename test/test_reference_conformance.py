"""The reference_2016 profile against the 2016 reference code's own runs (csm_bench conformance).

Short windows of the runs in ../shared/reference/runs (positions are compared only before the
first topology change; fracture is chaotic and is compared statistically by the benchmark, not
here). Skipped when the reference data is absent.
"""

from __future__ import annotations

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

from csm_ros.bench import conformance as cf  # noqa: E402
from csm_ros.solver.params import ParamError, SimParams, apply_overrides  # noqa: E402


def _runs():
    root = cf.runs_dir()
    if root is None:
        pytest.skip("reference runs not found (../shared/reference/runs beside the reference scenes, or "
                    "CSM_REFERENCE_DIR): they ship with the CI workspace only")
    return root


def _worst(root, name, profile, frames):
    r = cf.run_conformance_one(root, name, profile=profile, device="cpu", frames=frames)
    expected = [f for f in cf.load_run(root, name)["frames"] if 0 < f <= frames]
    assert sorted(f for f in r["errors"] if f > 0) == sorted(expected)  # all matched: no topology change
    return max(r["errors"][f] for f in expected), r


# (run, frames, bound on the worst relative RMS error of the reference_2016 profile): measured
# 3.5e-7, 4.8e-6 (impact at frame 42, squash and bounce) and 4.0e-5 (float32
# round-off grows in this plastic scene: a 3e-7 m perturbation of the start grows alike), see
# docs/PROFILES.md
@pytest.mark.parametrize("name, frames, bound", [
    ("cubeTwistPlastic", 300, 1e-5),
    ("ballDrop", 300, 1e-4),
    ("brokenHeart", 30, 1e-4),
])
def test_reference_profile_follows_the_reference_run(name, frames, bound):
    root = _runs()
    worst, r = _worst(root, name, "reference_2016", frames)
    assert worst <= bound, r["errors"]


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
