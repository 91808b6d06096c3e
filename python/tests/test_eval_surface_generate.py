"""micelle.evaluate (equal to `micelle eval --json`), surface, generate."""

import json
import subprocess

import numpy as np
import pytest

import micelle
from conftest import MODELS


def _without_timings(value):
    if isinstance(value, dict):
        return {k: _without_timings(v) for k, v in value.items() if k != "ms_per_frame"}
    if isinstance(value, list):
        return [_without_timings(v) for v in value]
    return value


@pytest.mark.parametrize(
    "model, extra",
    [("cconv-dlf", {}), ("micelle-6k", {"rk2": True})],
)
def test_evaluate_equals_the_cli_json(three_frames, micelle_bin, model, extra):
    path = MODELS / f"{model}.safetensors"
    r = micelle.evaluate(path, three_frames, **extra)
    assert isinstance(r, micelle.EvalResult)
    assert r.scenes == 1 and 0 < r.err_n1_mm < 5 and r.arch == model.split("-")[0]
    assert r.per_scene[0].scene == "sim_0001"
    flags = ["--rk2"] if extra else []
    cli = subprocess.run(
        [micelle_bin, "eval", "--model", str(path), "--data", str(three_frames), "--json", *flags],
        check=True, capture_output=True, text=True,
    )
    expected = json.loads(cli.stdout)
    # Every number equal, bit for bit, but the wall-clock timings.
    assert _without_timings(dict(r)) == _without_timings(expected)


def test_evaluate_refuses_options_the_model_ignores(three_frames, tmp_path):
    with pytest.raises(ValueError, match="a CConv model; rk2 only act on a Micelle model"):
        micelle.evaluate(MODELS / "cconv-dlf.safetensors", three_frames, rk2=True)
    with pytest.raises(ValueError, match="scale must be positive"):
        micelle.evaluate(MODELS / "cconv-dlf.safetensors", three_frames, scale=-1.0)
    with pytest.raises(OSError):
        micelle.evaluate(MODELS / "cconv-dlf.safetensors", tmp_path / "nothing")


def test_surface_of_a_block_is_a_closed_mesh():
    g = np.arange(10, dtype=np.float32) * 0.05
    block = np.stack(np.meshgrid(g, g, g, indexing="ij"), -1).reshape(-1, 3)
    m = micelle.surface(block, normals=True)
    assert m.vertices.dtype == np.float32 and m.triangles.dtype == np.uint32
    assert m.triangles.max() < len(m.vertices) and m.normals.shape == m.vertices.shape
    # Closed: every edge is shared by two triangles.
    t = m.triangles.astype(np.int64)
    edges = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(edges, axis=0, return_counts=True)
    assert (counts == 2).all()
    lo, hi = m.vertices.min(0), m.vertices.max(0)
    assert (lo > -0.1).all() and (hi < 0.55).all()
    assert micelle.surface(block).normals is None
    with pytest.raises(ValueError, match="no particle"):
        micelle.surface(np.zeros((0, 3), np.float32))
    with pytest.raises(ValueError, match="cube size"):
        micelle.surface(block, cube_size=0.0)


def test_generate_makes_a_small_data_set(tmp_path):
    out = tmp_path / "data"
    s = micelle.generate(out, 1, valid=1, seed=7, frames=2, particles=300)
    assert s.made == 2 and s.failed == [] and s.scenes == 2
    again = micelle.generate(out, 1, valid=1, seed=7, frames=2, particles=300)
    assert again.made == 0 and again.skipped == 2
    (rec,) = sorted((out / "train").glob("*.msgpack.zst"))
    frames = micelle.read_record(rec)
    assert len(frames) == 3 and frames[0]["pos"].shape == (300, 3)
    with pytest.raises(ValueError, match="dataset='7k'"):
        micelle.generate(out, 1, dataset="7k")


def test_the_example_rolls_out_and_draws_its_figure(tmp_path):
    import pathlib
    import sys

    from conftest import REPO

    png = tmp_path / "rollout.png"
    r = subprocess.run(
        [sys.executable, str(REPO / "examples" / "rollout.py"), "--frames", "5", "--out", str(png)],
        capture_output=True, text=True, cwd=tmp_path,
    )
    assert r.returncode == 0, r.stderr
    assert "micelle: 8000 particles, 5 frames" in r.stdout and "dfsph (ground truth)" in r.stdout
    assert pathlib.Path(png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
