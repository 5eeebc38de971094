"""csm_bench accuracy on a tiny elastic scene: errors, sweep ordering, JSON fields, physics checks."""

import argparse
import json
import math

import numpy as np
import pytest

from csm_ros.bench import accuracy
from factories import box_scene, ground


def tiny_scene():
    """A 325-particle elastic box falling onto the ground (no interactions, no fracture)."""
    return box_scene(size=(0.6, 0.2, 0.2), n_clusters=6, planes=[ground(-0.3)],
                     params={"material.stiffness": 0.5, "material.max_stretch": 0.05})


@pytest.fixture(scope="module")
def result():
    return accuracy.run_accuracy(tiny_scene(), device="cpu", duration=0.4, substeps=(1, 2, 4), iterations=(1, 4),
                                 warmup=False, timing_repeats=1, log=lambda *a, **k: None)


def test_reference_against_itself_has_zero_error():
    scene = tiny_scene()
    s = accuracy.Setting(2, 4)
    ref = accuracy.run_setting(scene, s, device="cpu", steps=10, keep_positions=True)
    again = accuracy.run_setting(scene, s, device="cpu", steps=10, reference=ref)
    assert again["matched_steps"] == 10
    assert again["error_rms"] == 0.0 and again["error_max"] == 0.0


def test_coarser_substeps_have_larger_error(result):
    by = {(r["substeps"], r["iterations"]): r for r in result["runs"]}
    for it in (1, 4):
        e1, e2, e4 = (by[(s, it)]["error_rms"] for s in (1, 2, 4))
        assert e1 > e2 > e4 > 0.0, (it, e1, e2, e4)
    assert result["reference"]["error_rms"] == 0.0
    # the reference is the scene's own setting (1 substep, 4 iterations) x16 substeps, x4 iterations, float64
    assert result["own_setting"] == "s1 i4" and result["reference_setting"] == "s16 i16 f64"


def test_result_fields_and_json(result, tmp_path):
    from csm_ros.bench.provenance import run_header
    from csm_ros.bench.report import emit

    path = tmp_path / "acc.json"
    emit(run_header(["accuracy"], ["cpu"]), accuracy.accuracy_text(result), result, str(path))
    data = json.loads(path.read_text())
    assert set(data) == {"header", "result"}
    r = data["result"]
    for key in ("scene", "device", "duration_s", "dt_s", "diagonal_m", "reference", "runs", "recommended",
                "own_setting", "reference_setting"):
        assert key in r, key
    assert len(r["runs"]) == 6 + 3  # s1,2,4 x i1,4 in float32, s1,2,4 at the own i4 in float64
    for run in r["runs"]:
        for key in ("setting", "substeps", "iterations", "precision", "error_rms", "error_max", "matched_steps",
                    "ms_per_simulated_s", "first_fracture_s", "fractures", "fragments_end", "pareto", "finite"):
            assert key in run, key
        assert run["ms_per_simulated_s"] > 0 and run["finite"]
    assert any(run["pareto"] for run in r["runs"])
    assert r["reference"]["precision"] == "float64"
    # float64 rows: the same discretisation as the float32 rows of their setting, so nearly the
    # same error (round-off is far below it in this smooth scene), and still converging
    by = {(x["substeps"], x["iterations"], x["precision"]): x for x in r["runs"]}
    for s in (1, 2, 4):
        e32, e64 = by[(s, 4, "float32")]["error_rms"], by[(s, 4, "float64")]["error_rms"]
        assert abs(e32 - e64) < 0.1 * e32, (s, e32, e64)
    assert by[(1, 4, "float64")]["error_rms"] > by[(2, 4, "float64")]["error_rms"] > by[(4, 4, "float64")]["error_rms"]
    assert r["recommended"]["setting"] in {x["setting"] for x in r["runs"]}


def test_markdown_and_plot(result, tmp_path):
    md = accuracy.accuracy_markdown(result)
    assert md.count("\n") == len(result["runs"]) + 2  # header, rule, reference, runs
    png = tmp_path / "p.png"
    accuracy.plot_accuracy(result, str(png))
    assert png.stat().st_size > 1000


def test_pareto_front():
    pts = [(1.0, 0.5), (2.0, 0.2), (3.0, 0.3), (4.0, 0.1), (5.0, math.nan)]
    assert accuracy.pareto_front(pts) == [0, 1, 3]


def test_physics_checks_are_finite_and_bounded():
    r = accuracy.run_physics("cpu", scale=0.1)
    checks = {c["name"]: c for c in r["checks"]}
    for c in checks.values():
        for k, v in c.items():
            if isinstance(v, float):
                assert np.isfinite(v), (c["name"], k)
    assert checks["free_flight"]["linear_drift_rel_max"] < 1e-5
    assert checks["free_flight"]["angular_drift_rel_max"] < 1e-3
    assert checks["free_flight_strain_limited"]["linear_drift_rel_max"] < 1e-5
    assert checks["rigid_rotation"]["shape_error_max"] < 1e-3
    rec = checks["elastic_recovery"]
    assert rec["shape_error_end"] < rec["shape_error_start"] / 2
    energy = checks["long_elastic_energy"]
    assert energy["finite"] and energy["peak_last_over_peak_first"] < 1.1


def test_cli_arguments_parse():
    parser = argparse.ArgumentParser()
    accuracy.add_arguments(parser)
    args = parser.parse_args(["--scene", "bar", "--substeps", "1,2", "--iterations", "4", "--duration", "0.5"])
    assert args.scene == ["bar"] and args.substeps == [1, 2] and args.iterations == [4]
    with pytest.raises(SystemExit):
        parser.parse_args(["--substeps", "0,x"])
