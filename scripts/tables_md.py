#!/usr/bin/env python3
"""The README's model tables (issue 17) as markdown, from the JSON files that
scripts/retrain_tables.sh writes: `scripts/tables_md.py OUT`. Files that are
missing leave their rows out."""
import json
import os
import sys

out = sys.argv[1]


def load(name):
    p = os.path.join(out, name)
    return json.load(open(p)) if os.path.exists(p) else None


def pct(x):
    return f"{100 * x:.1f} %"


def eval_cells(e):
    if e is None:
        return ["—"] * 5
    return [f"{e['err_n1_mm']:.2f}", f"{e['err_n2_mm']:.2f}", f"{e['whole_seq_mm']:.1f}",
            f"{e['whole_seq_dlf_mm']:.1f}", pct(e["left_box_frac"])]


def eval_table(rows, sets):
    head = "| model | " + " | ".join(
        f"{s} n+1 | n+2 | whole-seq | DLF var. | left box" for s in sets) + " |"
    print(head)
    print("|---|" + "---:|" * (5 * len(sets)))
    for label, name in rows:
        cells = []
        for s in sets:
            cells += eval_cells(load(f"eval_{name}_{s}.json"))
        if any(c != "—" for c in cells):
            print(f"| {label} | " + " | ".join(cells) + " |")
    print()


print("## Table 1 (valid = 4 held-out 16 s scenes of data/long6k; reference = 2 s SPlisHSPlasH; long = 10 s SPlisHSPlasH)\n")
rows = [("cconv-dlf (published)", "cconv-dlf"), ("cconv-6k", "cconv-6k"),
        ("micelle-6k", "micelle-6k"), ("micelle-6k + NN-RK2", "micelle-6k-rk2"),
        ("micelle-6k + NN-RK2 as printed (no gravity on the skipped frame)", "micelle-6k-rk2-paper"),
        ("micelle-6k + NN-RK2 with the last acceleration", "micelle-6k-rk2-accel")]
eval_table(rows, ["valid", "reference", "long"])

print("## n+1 at the walls / inside, per set\n")
# (n+1 does not depend on the NN-RK2 form: one row per model.)
for label, name in rows[:3]:
    cells = []
    for s in ["valid", "reference", "long"]:
        e = load(f"eval_{name}_{s}.json")
        cells.append("—" if e is None else f"{e['err_n1_near_walls_mm']:.2f} / {e['err_n1_interior_mm']:.2f}")
    print(f"| {label} | " + " | ".join(cells) + " |")
print()

print("## Equal budget from scratch and ablations (200 x 16)\n")
eval_table([("CConv", "cconv-scratch"), ("Micelle net", "micelle-scratch"),
            ("Micelle net + NN-RK2", "micelle-scratch-rk2"),
            ("Micelle net, octree by density only", "micelle-density"),
            ("Micelle net, Euler 2Δt (stride 2)", "micelle-stride2")], ["valid", "reference"])

print("## Training runs\n")
for name in ["cconv-6k", "cconv-scratch", "micelle-scratch", "micelle-density", "micelle-stride2"]:
    t = load(f"models/{name}.train.json")
    if t:
        r = t["recipe"]
        print(f"- {name}: {r['iterations']} x {r['batch']}, lr {r['lr']}, seed {r['seed']}, "
              f"final loss {r['final_loss_mean_last10']:.3f}, {r['seconds']:.0f} s "
              f"({r['seconds_per_iteration']:.2f} s/it), commit {r['commit']}")
print()

print("## Demo scene, no projection unless named (KE and height: last second)\n")
print("| rollout | frames | KE last s (J/kg) | height end (m) | compression last s | p99 max | outside max / end | error |")
print("|---|---:|---:|---:|---:|---:|---:|---|")
for label, name in [("DFSPH", "demo_dfsph"), ("cconv-dlf, 10 s", "demo10_cconv-dlf"),
                    ("cconv-6k, 10 s", "demo10_cconv-6k"), ("micelle-6k, 10 s", "demo10_micelle-6k"),
                    ("micelle-6k + NN-RK2, 10 s", "demo10_micelle-6k-rk2"),
                    ("micelle-6k + NN-RK2 as printed, 10 s", "demo10_micelle-6k-rk2-paper"),
                    ("micelle-6k + NN-RK2 with the last acceleration, 10 s", "demo10_micelle-6k-rk2-accel"),
                    ("micelle-6k + NN-RK2, 10 s, projected", "demo10_micelle-6k-rk2_projected"),
                    ("cconv-dlf, 20 s", "demo_cconv-dlf"), ("cconv-6k, 20 s", "demo_cconv-6k"),
                    ("micelle-6k, 20 s", "demo_micelle-6k"), ("micelle-6k + NN-RK2, 20 s", "demo_micelle-6k-rk2")]:
    d = load(f"{name}.json")
    if d is None:
        continue
    p = d["plausibility"]
    err = ""
    ep = os.path.join(out, f"{name}.err")
    if os.path.exists(ep) and os.path.getsize(ep):
        err = open(ep).read().strip().splitlines()[-1][:80]
    print(f"| {label} | {p['frames'] - 1} | {p['kinetic_energy_late']:.4f} | {p['height_final_m']:.3f} | "
          f"{p['compression_late_pct']:.1f} % | {p['compression_p99_max_pct']:.0f} % | "
          f"{p['outside_max']} / {p['outside_final']} | {err} |")
print()

e = load("eval_micelle-6k-rk2_valid.json")
if e and e.get("scales"):
    s = e["scales"]
    print("## Scale head on the valid split\n")
    print(f"accuracy {s['accuracy']:.3f}; calm frames ({s['calm']['frames']}): predicted "
          f"{s['calm']['predicted_particles_per_micelle']:.1f} vs exact {s['calm']['exact_particles_per_micelle']:.1f} "
          f"particles per micelle; moving ({s['moving']['frames']}): "
          f"{s['moving']['predicted_particles_per_micelle']:.1f} vs {s['moving']['exact_particles_per_micelle']:.1f}\n")
    print("| exact \\ predicted | " + " | ".join(str(i) for i in range(len(s["confusion"]))) + " |")
    print("|---|" + "---:|" * len(s["confusion"]))
    for i, r in enumerate(s["confusion"]):
        if sum(r):
            print(f"| {i} | " + " | ".join(str(v) for v in r) + " |")
