"""micelle.read_record / write_record: DeepLagrangianFluids' format, byte for byte."""

import numpy as np
import pytest

import micelle
from conftest import FIXTURES


def test_frames_are_dicts_of_numpy_arrays():
    frames = micelle.read_record(FIXTURES / "fixture_sim_0000_00.msgpack.zst")
    assert len(frames) == 3
    f0 = frames[0]
    assert list(f0) == ["box", "box_normals", "frame_id", "scene_id", "pos", "vel", "m", "viscosity"]
    assert f0["pos"].shape == (40, 3) and f0["pos"].dtype == np.float32
    assert f0["box"].shape == (200, 3) and f0["m"].shape == (40,)
    assert [f["frame_id"] for f in frames] == [0, 1, 2]
    assert "box" not in frames[1]


def test_plain_msgpack_round_trip_is_byte_equal_to_dlfs_file(tmp_path):
    src = FIXTURES / "fixture_sim_0000_00.msgpack"
    out = tmp_path / "again.msgpack"
    micelle.write_record(out, micelle.read_record(src))
    assert out.read_bytes() == src.read_bytes()


def test_a_record_micelle_wrote_reads_and_writes_back_byte_equal(tmp_path, micelle_bin):
    import subprocess

    out = tmp_path / "roll"
    subprocess.run(
        [micelle_bin, "simulate", "--solver", "cconv", "--init",
         str(FIXTURES / "sim_0001_00_first3.msgpack.zst"), "--frames", "3", "--out", str(out)],
        check=True, capture_output=True,
    )
    (rec,) = sorted(out.glob("*.msgpack.zst"))
    again = tmp_path / rec.name
    micelle.write_record(again, micelle.read_record(rec))
    assert again.read_bytes() == rec.read_bytes()


def test_other_arrays_keep_their_dtype_and_float64_is_converted(tmp_path):
    frames = micelle.read_record(FIXTURES / "fixture_sim_0000_00.msgpack.zst")
    frames[1]["ids"] = np.arange(40, dtype=np.int64)
    frames[1]["age"] = np.linspace(0, 1, 80, dtype=np.float16).reshape(40, 2)
    frames[2]["pos"] = frames[2]["pos"].astype(np.float64)
    frames[2]["m"] = frames[2]["m"].astype(np.float64)
    path = tmp_path / "x.msgpack.zst"
    micelle.write_record(path, frames, level=3)
    back = micelle.read_record(path)
    assert np.array_equal(back[1]["ids"], frames[1]["ids"]) and back[1]["ids"].dtype == np.int64
    assert np.array_equal(back[1]["age"], frames[1]["age"]) and back[1]["age"].shape == (40, 2)
    assert back[2]["pos"].dtype == np.float32
    assert np.array_equal(back[2]["pos"], frames[2]["pos"].astype(np.float32))


def test_bad_records_and_frames_are_refused_with_the_file_named(tmp_path):
    with pytest.raises(FileNotFoundError, match="none.msgpack.zst"):
        micelle.read_record(tmp_path / "none.msgpack.zst")
    full = (FIXTURES / "fixture_sim_0000_00.msgpack.zst").read_bytes()
    cut = tmp_path / "cut.msgpack.zst"
    cut.write_bytes(full[: len(full) // 2])
    with pytest.raises(ValueError, match="cut.msgpack.zst"):
        micelle.read_record(cut)
    frames = micelle.read_record(FIXTURES / "fixture_sim_0000_00.msgpack")
    out = tmp_path / "out.msgpack.zst"
    bad = [dict(f) for f in frames]
    bad[1]["pos"] = bad[1]["pos"].astype(np.int32)
    with pytest.raises(micelle.DTypeError, match="frame 1: pos"):
        micelle.write_record(out, bad)
    bad = [dict(f) for f in frames]
    del bad[2]["vel"]
    with pytest.raises(ValueError, match="frame 2: no 'vel'"):
        micelle.write_record(out, bad)
    bad = [dict(f) for f in frames]
    bad[0]["vel"] = bad[0]["vel"][1:]
    with pytest.raises(ValueError, match="frame 0: 40 positions but 39 velocities"):
        micelle.write_record(out, bad)
    # Nothing was written by the refused calls.
    assert not out.exists()
