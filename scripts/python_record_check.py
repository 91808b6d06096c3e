"""Cross-check micelle's record files with the Python stack DeepLagrangianFluids uses.

Run in a throwaway virtual environment (the project does not depend on Python):

    python3 -m venv /tmp/venv && /tmp/venv/bin/pip install msgpack msgpack-numpy zstandard numpy
    /tmp/venv/bin/python scripts/python_record_check.py out/demo/default_box_00.msgpack.zst [REFERENCE.msgpack.zst ...]

For each file: it must load with msgpack + msgpack_numpy + zstandard exactly as DLF's
`read_record_file` does, with DLF's keys, dtypes and shapes, and a fresh msgpack-numpy
re-encode of what was loaded must equal the file's msgpack payload byte for byte.
"""

import importlib.metadata as md
import sys

import msgpack
import msgpack_numpy
import numpy as np
import zstandard as zstd

KEYS = ["frame_id", "scene_id", "pos", "vel", "m", "viscosity"]


def check(path):
    raw = zstd.ZstdDecompressor().decompress(open(path, "rb").read())
    frames = msgpack.unpackb(raw, raw=False, object_hook=msgpack_numpy.decode)
    assert isinstance(frames, list) and frames, "not a list of frames"
    first = frames[0]
    assert list(first.keys())[:2] == ["box", "box_normals"], list(first.keys())
    assert first["box"].dtype == np.float32 and first["box"].shape[1] == 3
    for k, f in enumerate(frames):
        missing = [key for key in KEYS if key not in f]
        assert not missing, f"frame {k}: missing {missing}"
        assert isinstance(f["frame_id"], np.int64), type(f["frame_id"])
        assert f["pos"].dtype == np.float32 and f["pos"].shape == f["vel"].shape
        assert f["m"].shape == (f["pos"].shape[0],)
    again = msgpack.packb(frames, use_bin_type=True, default=msgpack_numpy.encode)
    assert again == raw, "msgpack-numpy re-encode differs from the file's payload"
    return len(frames), first["pos"].shape[0], first["box"].shape[0]


def main():
    versions = {k: md.version(k) for k in ["msgpack", "msgpack-numpy", "zstandard", "numpy"]}
    print("python", sys.version.split()[0], versions)
    for path in sys.argv[1:]:
        n, particles, walls = check(path)
        print(f"OK {path}: {n} frames, {particles} particles, {walls} wall particles, byte-identical re-encode")


if __name__ == "__main__":
    main()
