#!/usr/bin/env python3
"""Tables of scripts/dambreak_table1.sh's outputs (Table 1's DamBreak half) in
Markdown, beside the paper's printed row, and the PNG strip of the rollouts.
Usage: scripts/dambreak_table1.py OUT [STRIP.png] (the strip needs matplotlib)"""
import json
import os
import sys

# Liu et al. 2023, Table 1, "Results on DPI DamBreak": n+1, n+2 (mm), d^n (mm), ms.
PAPER = [
    ("CConv (Ummenhofer et al.)", 0.62, 1.49, 16.98, 12.55),
    ("CConv* (their re-run)", 0.63, 1.46, 17.03, 12.71),
    ("Ours (w/o NN-RK2)", 0.74, 1.78, 18.79, 6.78),
    ("Ours", 0.74, 1.91, 20.05, 3.29),
]
ROWS = [  # (eval file, bench label, name)
    ("eval_cconv.json", "cconv", "cconv-dambreak"),
    ("eval_micelle.json", "micelle", "micelle-dambreak, one call per frame"),
    ("eval_micelle_rk2.json", "micelle+rk2", "micelle-dambreak + NN-RK2"),
    ("eval_micelle_rk2_relax2.json", "micelle+rk2+relax2",
     "micelle-dambreak + NN-RK2, 2 relaxation passes"),
]
STRIP = [("pbf", "PBF (ground truth)"), ("cconv", "cconv-dambreak"),
         ("micelle", "micelle-dambreak"), ("micelle_rk2", "micelle-dambreak + NN-RK2")]
STRIP_FRAMES = [15, 30, 60, 120, 300]  # 0.25, 0.5, 1, 2, 5 s at 60 fps


def load(out, name):
    with open(os.path.join(out, name)) as f:
        return json.load(f)


def bench_ms(bench):
    ms = {}
    for r in bench["rows"]:
        label = r.get("label", r["solver"])
        ms.setdefault(label, r["ms_per_frame"])
    return ms


def mean(xs):
    return sum(xs) / len(xs)


def main():
    out = sys.argv[1]
    bench = load(out, "bench.json")
    ms = bench_ms(bench)
    print("| model | n+1 mm | n+2 mm | whole-seq mm | DLF var. mm | left box | exploded | ms/frame | speed vs CConv |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---:|")
    for f, label, name in ROWS:
        e = load(out, f)
        print(f"| {name} | {e['err_n1_mm']:.2f} | {e['err_n2_mm']:.2f} | {e['whole_seq_mm']:.2f} | "
              f"{e['whole_seq_dlf_mm']:.2f} | {100 * e['left_box_frac']:.1f} % | {len(e['exploded'])} | "
              f"{ms[label]:.1f} | {ms['cconv'] / ms[label]:.2f}x |")
    for name, n1, n2, d, t in PAPER:
        print(f"| *paper: {name}* | {n1} | {n2} | {d} | | | | {t} | {PAPER[0][4] / t:.2f}x |")
    print()
    print(f"PBF in the same bench run: {ms['pbf']:.1f} ms per 1/60 s frame.")
    print()
    print("| model | KE last 1 s J/kg (model / truth) | height end m | compression last 1 s % | outside max |")
    print("|---|---:|---:|---:|---:|")
    for f, _, name in ROWS:
        p = load(out, f)["plausibility"]
        m = lambda side, k: mean([s[side][k] for s in p])
        mx = lambda side, k: max(s[side][k] for s in p)
        print(f"| {name} | {m('rollout', 'kinetic_energy_late'):.4f} / {m('ground_truth', 'kinetic_energy_late'):.4f} | "
              f"{m('rollout', 'height_final_m'):.3f} / {m('ground_truth', 'height_final_m'):.3f} | "
              f"{m('rollout', 'compression_late_pct'):.1f} / {m('ground_truth', 'compression_late_pct'):.1f} | "
              f"{mx('rollout', 'outside_max')} / {mx('ground_truth', 'outside_max')} |")
    stats = load(out, "eval_micelle.json").get("micelle_stats")
    if stats:
        print()
        print(f"Micelles (one call per frame): {stats['mean_micelles']:.0f} per call, "
              f"{stats['mean_particles_per_micelle']:.1f} particles per micelle.")
    if len(sys.argv) > 2:
        strip(out, sys.argv[2])


def strip(out, path):
    """Rows: the solvers; columns: 0.25, 0.5, 1, 2, 5 s (matplotlib, as the
    project's other plotting scripts)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.image as mpimg
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(STRIP), len(STRIP_FRAMES),
                             figsize=(2.4 * len(STRIP_FRAMES), 3.0 * len(STRIP)))
    for r, (solver, name) in enumerate(STRIP):
        for c, k in enumerate(STRIP_FRAMES):
            ax = axes[r][c]
            ax.imshow(mpimg.imread(os.path.join(out, f"png_{solver}", f"frame_{k:06d}.png")))
            ax.set_xticks([])
            ax.set_yticks([])
            if r == 0:
                ax.set_title(f"t = {k / 60:g} s")
            if c == 0:
                ax.set_ylabel(name)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


if __name__ == "__main__":
    main()
