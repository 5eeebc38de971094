"""scripts/reference_pictures.py on a made-up reference dump (no reference build needed)."""

import importlib.util
from pathlib import Path

import numpy as np
import pytest

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "reference_pictures.py"


@pytest.fixture(scope="module")
def rp():
    spec = importlib.util.spec_from_file_location("reference_pictures", SCRIPT)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _block(corner, n=6, spacing=0.05):
    g = np.arange(n) * spacing
    return np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3) + np.asarray(corner)


def _write_bin(path, x):
    with open(path, "wb") as f:
        f.write(np.int64(len(x)).tobytes())
        f.write(np.ascontiguousarray(x, np.float64).tobytes())


def test_pieces_by_distance_separates_blocks_largest_first(rp):
    x = np.concatenate([_block((0, 0, 0), n=3), _block((1, 0, 0), n=4), [[5.0, 5.0, 5.0]]])
    pieces = rp.pieces_by_distance(x, 1.5 * 0.05)
    assert np.bincount(pieces).tolist() == [64, 27, 1]
    assert set(pieces[27:91]) == {0} and set(pieces[:27]) == {1}


def test_a_made_up_heart_dump_gives_a_picture_with_two_pieces(rp, tmp_path):
    dump = tmp_path / "dumps" / "brokenHeart"
    dump.mkdir(parents=True)
    start = np.concatenate([_block((-0.15, 0, 0)), _block((0.15, 0, 0))])  # touching at frame 0
    end = np.concatenate([_block((-0.9, 0, 0)), _block((0.6, 0, 0))])      # apart at 8 s
    _write_bin(dump / "x_0000.bin", start)
    _write_bin(dump / "x_0300.bin", start)
    _write_bin(dump / "x_0480.bin", end)  # the picture time of broken_heart at dt 1/60
    (dump / "frames.csv").write_text("frame,ms,particles,clusters,finite,maxAbsPos,maxSpeed\n"
                                     "480,1.0,432,7,1,1.0,0.0\n")
    out = tmp_path / "out"
    assert rp.main([str(tmp_path / "dumps"), "-o", str(out)]) == 0
    png = out / "broken_heart.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert [p.name for p in out.iterdir()] == ["broken_heart.png"]  # only scenes with a dump
    s = rp.render_reference("broken_heart", tmp_path / "dumps", out)
    assert (s["frame"], s["pieces"], s["clusters"], s["particles"]) == (480, 2, 7, 432)
    assert s["spacing"] == pytest.approx(0.05)  # of the frame-0 lattice


def test_missing_dumps_are_a_clear_error(rp, tmp_path, capsys):
    assert rp.main([str(tmp_path / "nowhere")]) == 2
    assert "reference dumps" in capsys.readouterr().err
    assert rp.main([str(tmp_path), "fracturing_ball"]) == 2
    assert "no dump of fracturingBall" in capsys.readouterr().err
