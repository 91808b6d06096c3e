#!/usr/bin/env python3
"""Table 1's baseline rows (issue 37) from `micelle eval --json` files, beside
the paper's printed numbers. Reads EVALDIR/ARCH-300_SET.json for every ARCH and
SET present; a rollout is "unstable" where it exploded (a particle faster than
1,000 m/s or a non-finite state) or lost more than half of its particles.
Prints a markdown table. Usage: scripts/baselines_table1.py EVALDIR"""
import json
import os
import sys

ARCHS = [
    ("cconv", "CConv (from scratch)"),
    ("splinecnn", "SplineCNN convs (degree 1)"),
    ("splinecnn3", "SplineCNN convs (degree 3)"),
    ("kpconv", "KPConv"),
    ("convsp", "SPNets convs (ConvSP)"),
    ("pcnn", "PCNN convs"),
]
SETS = [
    ("dfsph", "SPlisHSPlasH 2 s (2 scenes)"),
    ("dfsph_long", "SPlisHSPlasH 10 s (1 scene)"),
    ("long6k", "held-out 16 s (4 scenes)"),
]
# The paper's Table 1, DFSPH 6K column (n+1, n+2, whole-sequence mm, ms/frame),
# as it prints DLF's rows; None where it prints "–".
PAPER = {
    "cconv": (0.56, 1.51, 29.50, 16.47),
    "splinecnn": (0.68, 1.93, "unstable", 281.92),
    "kpconv": (1.65, 4.54, "unstable", 57.89),
    "convsp": (None, None, None, 784.35),
    "pcnn": (0.67, 1.87, 32.51, 319.17),
}


def unstable(e):
    """Scenes whose rollout exploded or lost more than half its particles."""
    bad = {s for s, _ in e["exploded"]}
    bad |= {p["scene"] for p in e["per_scene"] if p["left_box_frac"] > 0.5}
    return sorted(bad)


def cell(x, digits=2):
    if x is None:
        return "–"
    if isinstance(x, str):
        return x
    return f"{x:.{digits}f}"


def main(evaldir):
    rows = []
    for set_name, set_title in SETS:
        for arch, title in ARCHS:
            path = os.path.join(evaldir, f"{arch}-300_{set_name}.json")
            if not os.path.exists(path):
                continue
            e = json.load(open(path))
            bad = unstable(e)
            paper = PAPER.get(arch, (None,) * 4)
            rows.append(
                f"| {set_title} | {title} | {cell(e['err_n1_mm'])} | {cell(e['err_n2_mm'])} "
                f"| {cell(e['whole_seq_mm'], 1)} | {100 * e['left_box_frac']:.1f} % "
                f"| {'unstable (' + ', '.join(bad) + ')' if bad else 'no'} "
                f"| {cell(paper[0])} / {cell(paper[1])} / {cell(paper[2])} |"
            )
    print("| set | model (300 × 16 from scratch) | n+1 mm | n+2 mm | whole-sequence mm | left box | unstable | paper n+1 / n+2 / whole (DLF's 6K data, 50,000 × 16) |")
    print("|---|---|---:|---:|---:|---:|---|---|")
    print("\n".join(rows))


if __name__ == "__main__":
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    main(sys.argv[1])
