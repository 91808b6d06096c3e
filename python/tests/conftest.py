"""Shared fixtures of the Python package's tests (run by tests/pytest.rs from
`cargo test --workspace --release`, or by hand: `pytest python/tests` in a
venv where `pip install ./python` ran, MICELLE_BIN naming the binary)."""

import os
import pathlib
import shutil

import pytest

REPO = pathlib.Path(__file__).resolve().parents[2]
FIXTURES = REPO / "tests" / "fixtures"
MODELS = REPO / "models"


@pytest.fixture
def three_frames(tmp_path):
    """A data folder with the first three frames of a SPlisHSPlasH reference scene."""
    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(FIXTURES / "sim_0001_00_first3.msgpack.zst", data / "sim_0001_00.msgpack.zst")
    return data


@pytest.fixture
def micelle_bin():
    """The `micelle` binary of the same checkout."""
    path = os.environ.get("MICELLE_BIN") or str(REPO / "target" / "release" / "micelle")
    if not os.path.exists(path):
        pytest.fail(f"{path}: no micelle binary (set MICELLE_BIN or cargo build --release)")
    return path
