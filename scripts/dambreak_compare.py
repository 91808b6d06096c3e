"""The analysis half of scripts/dambreak_compare.sh (issue 36, docs/pbf.md).

    prepare RECORD OUT INFO   the block without jitter, clear of the walls -> OUT/start_00.msgpack.zst; OUT/box.obj
    compare OUT          front x(t), surface height, kinetic energy of OUT/{pbf,dfsph,
                         splishsplash_pbf} -> OUT/compare.json, OUT/compare.txt, OUT/compare.png
                         (the plot needs matplotlib; without it the numbers are still written)
"""

import glob
import json
import os
import sys

import msgpack
import msgpack_numpy
import numpy as np
import zstandard as zstd
from splishsplash_run import read_record as read

R = 0.025                 # DLF particle radius
CD = 0.01 / 1.1           # FleX collisionDistance in the records' units
FPS = 60.0


def frames(folder):
    out = []
    for f in sorted(glob.glob(os.path.join(folder, "*.msgpack.zst"))):
        out.extend(read(f))
    out.sort(key=lambda d: int(d["frame_id"]))
    return out


def prepare(record, out, offset):
    """The scene's block without its jitter, on the lattice of spacing 2r at the
    scene's (x, z) offset moved r away from the x and z walls, its bottom layer 2r
    above the floor: DFSPH turns the jitter's close pairs, and a lattice r from its
    walls, into a burst of pressure (9-12 J/kg of kinetic energy in the first frame,
    where the whole fall has 3.8 to give)."""
    f0 = dict(read(record)[0])
    n = len(f0["pos"])
    idx = np.arange(n)
    i, j, k = idx // (24 * 12), (idx // 12) % 24, idx % 12
    pos = np.stack([offset[0] / 1.1 + R + 2 * R * i, 2 * R + 2 * R * j, offset[1] / 1.1 + R + 2 * R * k], 1)
    pos = pos.astype(np.float32)
    f0["pos"] = pos
    data = msgpack.packb([f0], use_bin_type=True, default=msgpack_numpy.encode)
    open(os.path.join(out, "start_00.msgpack.zst"), "wb").write(zstd.ZstdCompressor(level=3).compress(data))
    b = np.array(f0["box"])
    lo, hi = b.min(0), b.max(0)
    g = R - CD
    x0, z0, x1, z1, y0, y1 = lo[0] - g, lo[2] - g, hi[0] + g, hi[2] + g, -g, 2.0
    v = [(x0, y0, z0), (x1, y0, z0), (x1, y0, z1), (x0, y0, z1), (x0, y1, z0), (x1, y1, z0), (x1, y1, z1), (x0, y1, z1)]
    q = [[0, 1, 2, 3], [4, 7, 6, 5], [0, 4, 5, 1], [1, 5, 6, 2], [2, 6, 7, 3], [3, 7, 4, 0]]
    with open(os.path.join(out, "box.obj"), "w") as f:
        for p in v:
            f.write("v %.6f %.6f %.6f\n" % p)
        for a in q:
            f.write("f %d %d %d\nf %d %d %d\n" % (a[0] + 1, a[1] + 1, a[2] + 1, a[0] + 1, a[2] + 1, a[3] + 1))
    json.dump({"lo": lo.tolist(), "hi": hi.tolist()}, open(os.path.join(out, "planes.json"), "w"))


def measures(fr, x_wall):
    t = np.array([int(f["frame_id"]) for f in fr]) / FPS
    front = np.array([np.percentile(f["pos"][:, 0], 99.5) - x_wall for f in fr])
    height = np.array([np.percentile(f["pos"][:, 1], 99) for f in fr])
    # A flat pool of depth H has mean height H/2: twice the mean is its depth,
    # waves averaged out.
    depth = np.array([2 * np.mean(f["pos"][:, 1]) for f in fr])
    ke = np.array([0.5 * (np.asarray(f["vel"]) ** 2).sum(1).mean() for f in fr])
    return t, front, height, ke, depth


def compare(out):
    planes = json.load(open(os.path.join(out, "planes.json")))
    x_wall = planes["lo"][0]
    runs = {}
    for name in ["pbf", "dfsph", "splishsplash_pbf"]:
        d = os.path.join(out, name)
        if os.path.isdir(d) and glob.glob(os.path.join(d, "*.msgpack.zst")):
            runs[name] = measures(frames(d), x_wall)
    t0, f0, h0, _, _ = runs["pbf"]
    h_init = np.percentile(read(os.path.join(out, "start_00.msgpack.zst"))[0]["pos"][:, 1], 99)
    res = {"x_wall": x_wall, "column_height_p99": float(h_init), "runs": {}}
    lines = ["front x(t) - x_wall (99.5th percentile of x, m) and surface height (99th percentile of y, m)",
             "t (s)  " + "  ".join(f"{n:>17}" for n in runs)]
    for tt in [0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.2, 1.5]:
        k = int(round(tt * FPS))
        lines.append(f"{tt:5.2f}  " + "  ".join(f"{r[1][k]:8.3f} {r[2][k]:8.3f}" for r in runs.values()))
    for name, (t, front, height, ke, depth) in runs.items():
        early = t <= 1.5
        n = min(len(front), len(f0))
        m = early[:n]
        settled = height[-int(FPS):].mean()
        res["runs"][name] = {
            "frames": int(len(t)),
            "settled_height_last_second": float(settled),
            "settled_depth_last_second": float(depth[-int(FPS):].mean()),
            "front_mean_rel_diff_to_pbf_t_le_1.5": float(np.mean(np.abs(front[:n][m] - f0[:n][m]) / np.maximum(f0[:n][m], 1e-6))),
            "front_max_rel_diff_to_pbf_t_le_1.5": float(np.max(np.abs(front[:n][m] - f0[:n][m]) / np.maximum(f0[:n][m], 1e-6))),
            "kinetic_energy_peak": float(ke.max()),
            "kinetic_energy_last_second_over_peak": float(ke[-int(FPS):].mean() / ke.max()),
        }
    hp = res["runs"]["pbf"]["settled_height_last_second"]
    lines.append("")
    for name, r in res["runs"].items():
        r["settled_height_rel_diff_to_pbf"] = r["settled_height_last_second"] / hp - 1.0
        r["settled_depth_rel_diff_to_pbf"] = r["settled_depth_last_second"] / res["runs"]["pbf"]["settled_depth_last_second"] - 1.0
        lines.append(f"{name}: surface height in the last second {r['settled_height_last_second']:.4f} m ({100 * r['settled_height_rel_diff_to_pbf']:+.1f} % vs pbf), "
                     f"depth (2 x mean y) {r['settled_depth_last_second']:.4f} m ({100 * r['settled_depth_rel_diff_to_pbf']:+.1f} %); "
                     f"front vs pbf for t <= 1.5 s: mean {100 * r['front_mean_rel_diff_to_pbf_t_le_1.5']:.1f} %, max {100 * r['front_max_rel_diff_to_pbf_t_le_1.5']:.1f} %; "
                     f"kinetic energy in the last second {100 * r['kinetic_energy_last_second_over_peak']:.3f} % of its peak")
    json.dump(res, open(os.path.join(out, "compare.json"), "w"), indent=1)
    open(os.path.join(out, "compare.txt"), "w").write("\n".join(lines) + "\n")
    print("\n".join(lines))
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("(matplotlib not installed: no plot)", file=sys.stderr)
        return
    fig, ax = plt.subplots(1, 3, figsize=(14, 4))
    for name, (t, front, height, ke, _) in runs.items():
        m = t <= 1.5
        ax[0].plot(t[m], front[m], label=name)
        ax[1].plot(t, height, label=name)
        ax[2].semilogy(t, np.maximum(ke, 1e-8), label=name)
    ax[0].set(xlabel="t (s)", ylabel="front x - x_wall (m)", title="dam-break front")
    ax[1].set(xlabel="t (s)", ylabel="99th percentile of y (m)", title="surface height")
    ax[2].set(xlabel="t (s)", ylabel="J/kg", title="kinetic energy")
    for a in ax:
        a.legend()
    fig.tight_layout()
    fig.savefig(os.path.join(out, "compare.png"), dpi=90)


if __name__ == "__main__":
    {"prepare": lambda: prepare(sys.argv[2], sys.argv[3], json.load(open(sys.argv[4]))["offset"]), "compare": lambda: compare(sys.argv[2])}[sys.argv[1]]()
