"""csm_bench smoke tests: every subcommand on tiny scenes and sizes, checked through its JSON.

No timing thresholds: the assertions are about structure and consistency (finite positive
times, ordered percentiles, counts equal to the scene's, pruned stages a subset of the forced
ones, clean node shutdown).
"""

from __future__ import annotations

import importlib.util
import json
import math

import pytest

from csm_ros.bench import cli
from csm_ros.bench.scale import fit_exponent
from csm_ros.bench.scene_source import reference_dir, resolve_scene_source
from csm_ros.bench.timing import summarize
from csm_ros.scenes import load_scene


def tiny_scene(path, *, fracture=True):
    """A floating box of about 500 particles in 8 clusters (no gravity), brittle when `fracture`."""
    extra = "    fracture.enabled: true\n    fracture.toughness: 0.05\n" if fracture else ""
    path.write_text(
        f"name: {path.stem}\n"
        "params:\n    solver.gravity: [0.0, 0.0, 0.0]\n" + extra +
        "bodies:\n  - name: box\n    shape: {type: box, size: [1.0, 0.2, 0.2]}\n    spacing: 0.05\n"
        "    mass: 0.01\n    clustering: {n_clusters: 8, neighbor_radius: 0.25}\n")
    return path


def run_json(tmp_path, args):
    out = tmp_path / "result.json"
    code = cli.main(args + ["--json", str(out)])
    doc = json.loads(out.read_text())
    assert set(doc) == {"header", "result"}
    h = doc["header"]
    assert h["command"].startswith("csm_bench " + args[0])
    assert h["warp_version"] and h["date"] and h["commit"]
    assert "cpu" in h["devices"] and h["devices"]["cpu"]
    return code, doc["result"]


def check_stats(s, count=None):
    for k in ("median_ms", "p5_ms", "p95_ms", "mean_ms"):
        assert math.isfinite(s[k]) and s[k] > 0, (k, s)
    assert s["min_ms"] <= s["p5_ms"] <= s["median_ms"] <= s["p95_ms"] <= s["max_ms"]
    if count is not None:
        assert s["count"] == count


def test_summarize_and_fit():
    s = summarize(list(range(1, 101)))
    assert s["median_ms"] == pytest.approx(50.5) and s["p5_ms"] == pytest.approx(5.95)
    assert s["p95_ms"] == pytest.approx(95.05) and s["count"] == 100
    assert summarize([])["count"] == 0 and math.isnan(summarize([])["median_ms"])
    n = [1e4, 1e5, 1e6]
    assert fit_exponent(n, [2e-3 * x ** 1.3 for x in n]) == pytest.approx(1.3)
    assert math.isnan(fit_exponent([10, 10], [1.0, 2.0]))
    assert cli.parse_sizes("20k, 1.5M,300") == [20000, 1500000, 300]


def test_speed(tmp_path):
    scene = tiny_scene(tmp_path / "tiny.yaml")
    code, r = run_json(tmp_path, ["speed", "--scene", str(scene), "--device", "cpu", "--steps", "6",
                                  "--warmup", "2", "--profile", "--profile-steps", "3"])
    assert code == 0
    check_stats(r["step"], count=6)
    assert r["particles_before"] == load_scene(scene).particle_count
    assert r["clusters_before"] > 0 and r["particles_after"] >= r["particles_before"]
    assert r["fractures_timed"] >= 0 and r["timed_steps"] == 6 and r["device"] == "cpu"
    assert "fracture" in r["stages"] and "match_clusters" in r["stages"]
    prof = r["profile"]
    assert prof["steps"] == 3 and "match_clusters" in prof["stage_median_ms"]
    assert all(v >= 0 and math.isfinite(v) for v in prof["stage_median_ms"].values())
    assert prof["total_median_ms"] > 0
    kinds = r["step_by_kind"]  # warm-up 2 = CAPTURE_AFTER_STEPS: the timed steps start with the capture
    assert sum(v["count"] for v in kinds.values()) == 6
    assert {k.split("+")[0] for k in kinds} <= {"graph", "capture", "eager"} and "graph" in kinds
    work = r["replayed_by_work"]  # the replayed steps again, split by what they had to do
    assert sum(v["count"] for v in work.values()) == kinds["graph"]["count"]
    assert all(k.startswith("limit binds in ") or k.startswith("limit idle") for k in work)


def test_speed_capture_after_option(tmp_path):
    from csm_ros.solver.step import solver

    scene = tiny_scene(tmp_path / "tiny.yaml")
    default = solver.CAPTURE_AFTER_STEPS
    try:
        code, r = run_json(tmp_path, ["speed", "--scene", str(scene), "--device", "cpu", "--steps", "5",
                                      "--warmup", "0", "--capture-after", "4"])
        assert code == 0 and solver.CAPTURE_AFTER_STEPS == 4
        counts = {}
        for k, v in r["step_by_kind"].items():
            counts[k.split("+")[0]] = counts.get(k.split("+")[0], 0) + v["count"]
        assert counts.get("eager", 0) >= 4 and counts.get("capture", 0) <= 1
    finally:
        solver.CAPTURE_AFTER_STEPS = default


def test_speed_unknown_scene_exits_2(tmp_path, capsys):
    assert cli.main(["speed", "--scene", "no_such_scene", "--device", "cpu", "--steps", "1"]) == 2
    assert "no_such_scene" in capsys.readouterr().err


def test_scale_with_plot(tmp_path):
    plot = tmp_path / "scale.png"
    code, r = run_json(tmp_path, ["scale", "--device", "cpu", "--sizes", "2000,8000", "--steps", "3",
                                  "--warmup", "1", "--plot", str(plot)])
    assert code == 0 and len(r["rows"]) == 2
    for req, row in zip((2000, 8000), r["rows"]):
        assert abs(row["particles"] - req) < 0.25 * req
        assert row["clusters"] > 0 and row["memberships"] >= row["particles"]
        check_stats(row["step"], count=3)
        assert row["particle_steps_per_second"] == pytest.approx(row["particles"] / (1e-3 * row["step"]["median_ms"]))
    assert math.isfinite(r["exponent_all"])
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_pruning(tmp_path):
    scene = tiny_scene(tmp_path / "tiny.yaml")
    code, r = run_json(tmp_path, ["pruning", "--scene", str(scene), "--device", "cpu", "--steps", "4",
                                  "--warmup", "1", "--block", "2", "--publish-repeats", "3"])
    assert code == 0
    pruned, forced = set(r["pruned"]["stages"]), set(r["forced"]["stages"])
    assert pruned < forced and "fracture" not in pruned  # made elastic-only
    assert set(r["stages_pruned_away"]) == forced - pruned
    check_stats(r["pruned"]["step"], count=4)
    check_stats(r["forced"]["step"], count=4)
    assert r["ratio_forced_over_pruned"] > 0
    pub = r["publishing"]
    assert pub["available"] and pub["points"] == load_scene(scene).particle_count
    assert pub["bytes"] > 28 * pub["points"]
    check_stats(pub["staging_and_packing"], count=3)


def test_compare_without_or_with_cuda(tmp_path):
    scene = tiny_scene(tmp_path / "tiny.yaml", fracture=False)
    code, r = run_json(tmp_path, ["compare", "--scene", str(scene), "--steps", "3", "--warmup", "1"])
    assert code == 0
    if r["cuda_available"]:
        assert [x["device"] for x in r["runs"]] == ["cpu", "cuda:0"] and r["ratio_cpu_over_cuda"] > 0
    else:
        assert r["runs"] == [] and r["ratio_cpu_over_cuda"] is None


def test_reference_absent_folder(tmp_path, monkeypatch):
    monkeypatch.setenv("CSM_REFERENCE_DIR", str(tmp_path / "nowhere"))
    code, r = run_json(tmp_path, ["reference", "--device", "cpu", "--steps", "1"])
    assert code == 0 and not r["available"] and "CSM_REFERENCE_DIR" in r["message"]
    assert cli.main(["speed", "--scene", "ref:brokenHeart", "--device", "cpu", "--steps", "1"]) == 2


@pytest.mark.skipif(reference_dir() is None, reason="../shared/reference/scenes is absent")
def test_reference_scene(tmp_path):
    code, r = run_json(tmp_path, ["reference", "--device", "cpu", "--steps", "2", "--warmup", "1",
                                  "--filter", "cube.json"])
    assert code == 0 and r["available"]
    assert [x["file"] for x in r["scenes"]] == ["cube.json"]
    row = r["scenes"][0]
    assert row["particles_before"] == load_scene(resolve_scene_source("ref:cube")).particle_count
    check_stats(row["step"], count=2)


@pytest.mark.parametrize("name", sorted(cli.EXTERNAL_SUBCOMMANDS))
def test_external_subcommands_lazy(name, capsys):
    if importlib.util.find_spec(cli.EXTERNAL_SUBCOMMANDS[name]) is not None:
        pytest.skip(f"{cli.EXTERNAL_SUBCOMMANDS[name]} exists; it is tested with its module")
    assert cli.main([name, "--anything"]) == 2
    assert "not available" in capsys.readouterr().err


def test_node_end_to_end(tmp_path):
    pytest.importorskip("rclpy")
    scene = tiny_scene(tmp_path / "tiny.yaml", fracture=False)
    code, r = run_json(tmp_path, ["node", "--scene", str(scene), "--seconds", "3", "--realtime-factor", "1",
                                  "--startup-timeout", "30"])
    assert code == 0
    assert r["clouds_received"] > 0 and r["points_per_cloud"] == load_scene(scene).particle_count
    # at most every step's cloud (one more or less at either end of the window: the clock of a
    # step goes out before the step, its cloud after it)
    assert r["steps_per_second_clock"] > 0 and 0 < r["received_over_steps"] <= 1.0 + 2.0 / r["steps_seen_on_clock"]
    assert r["latency_matched"] > 0 and r["latency_step_end_to_receipt"]["median_ms"] > 0
    # the frame is the step period at real time (1/60 s), and the late count a count of clouds
    assert abs(r["frame_ms"] - 1e3 / 60) < 0.5
    assert 0 <= r["clouds_late_over_one_frame"] <= r["clouds_received"]
    assert r["serialization"]["bytes"] > 28 * r["points_per_cloud"]
    assert r["shutdown"] == {"returncode": 0, "killed": False}


def test_cluster_block_option(tmp_path, monkeypatch):
    """--cluster-block sets the threads per cluster of the cluster kernels (a CUDA tuning knob;
    CPU blocks stay one lane wide) and is recorded in the header's command line."""
    from csm_ros.solver.kernels import reductions

    monkeypatch.setattr(reductions, "CLUSTER_BLOCK", reductions.CLUSTER_BLOCK)  # restored afterwards
    scene = tiny_scene(tmp_path / "tiny.yaml", fracture=False)
    out = tmp_path / "r.json"
    assert cli.main(["speed", "--scene", str(scene), "--device", "cpu", "--steps", "2", "--warmup", "1",
                     "--cluster-block", "64", "--json", str(out)]) == 0
    assert reductions.CLUSTER_BLOCK == 64
    assert "--cluster-block 64" in json.loads(out.read_text())["header"]["command"]
    for bad in ("0", "2048", "x"):
        with pytest.raises(SystemExit):
            cli.main(["speed", "--scene", str(scene), "--device", "cpu", "--cluster-block", bad])


def test_precision_float64_against_float32(tmp_path):
    scene = tiny_scene(tmp_path / "tiny.yaml")
    code, r = run_json(tmp_path, ["precision", "--scene", str(scene), "--device", "cpu", "--steps", "8",
                                  "--warmup", "2", "--block", "2"])
    assert code == 0
    for p in ("float32", "float64"):
        check_stats(r["steps"][p], count=8)
    assert r["ratio_mean"] == pytest.approx(r["steps"]["float64"]["mean_ms"] / r["steps"]["float32"]["mean_ms"])
    # the same motion, apart by float32 round-off only
    assert r["max_position_difference_m"] is not None and 0.0 < r["max_position_difference_m"] < 1e-3


def test_graph_replay_against_eager(tmp_path):
    scene = tiny_scene(tmp_path / "tiny.yaml")
    code, r = run_json(tmp_path, ["graph", "--scene", str(scene), "--device", "cpu", "--steps", "8",
                                  "--warmup", "2", "--block", "2"])
    assert code == 0
    check_stats(r["graph"], count=8)
    check_stats(r["eager"], count=8)
    assert r["graph_replayed"] and r["same_particle_count"]
    assert r["max_position_difference_m"] == 0.0  # the replayed step is the eager step
    assert r["ratio_eager_over_graph"] == pytest.approx(r["eager"]["median_ms"] / r["graph"]["median_ms"])


def test_threads_scaling(tmp_path):
    scene = tiny_scene(tmp_path / "tiny.yaml")
    code, r = run_json(tmp_path, ["threads", "--scenes", str(scene), "--threads", "1,2", "--steps", "6",
                                  "--warmup", "3", "--block", "2"])
    assert code == 0 and r["threads"] == [1, 2]
    (sc,) = r["scenes"]
    assert sc["particles"] == load_scene(scene).particle_count
    assert [run["cpu_threads"] for run in sc["runs"]] == [1, 2]
    for run in sc["runs"]:
        check_stats(run["step"], count=6)
        assert run["same_state_as_first"]  # the thread count changes no result
        assert run["threads_used"] == 1  # a 500-particle box is too small to split
        assert run["step"]["p99_ms"] <= run["step"]["max_ms"]
    first = sc["runs"][0]
    assert first["speedup_median"] == 1.0 and first["speedup_mean"] == 1.0
    second = sc["runs"][1]
    assert second["speedup_median"] == pytest.approx(first["step"]["median_ms"] / second["step"]["median_ms"])


def test_threads_rejects_bad_thread_counts(capsys):
    with pytest.raises(SystemExit):
        cli.main(["threads", "--threads", "0,2"])
    with pytest.raises(SystemExit):
        cli.main(["threads", "--threads", "two"])
