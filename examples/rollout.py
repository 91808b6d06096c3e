"""Roll out the demo scene with the shipped Micelle net and with DFSPH, the
ground-truth solver, and plot their kinetic energy and height against time.

    pip install ./python matplotlib
    python examples/rollout.py                   # 10 s, writes out/python/rollout.png
    python examples/rollout.py --frames 100 --rk2 --out /tmp/r.png
"""

import argparse
import os
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

import micelle  # noqa: E402


def roll_out(sim, frames):
    """Time, kinetic energy (J/kg) and height (m) of every frame, and seconds per step."""
    t, ke, height = [], [], []

    def measure(s):
        p = s.plausibility()
        t.append(s.time)
        ke.append(p.kinetic_energy)
        height.append(p.height_m)

    measure(sim)
    start = time.perf_counter()
    sim.run(frames, callback=measure)
    per_step = (time.perf_counter() - start) / frames
    return t, ke, height, per_step


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=500, help="frames after frame 0 (50 per second)")
    ap.add_argument("--rk2", action="store_true", help="the Micelle net two frames per network call")
    ap.add_argument("--out", default="out/python/rollout.png", help="the figure (PNG)")
    a = ap.parse_args()

    runs = {
        "micelle" + ("+rk2" if a.rk2 else ""): micelle.Simulator("micelle", rk2=a.rk2),
        "dfsph (ground truth)": micelle.Simulator("dfsph"),
    }
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
    for name, sim in runs.items():
        t, ke, height, per_step = roll_out(sim, a.frames)
        print(
            f"{name}: {len(sim)} particles, {a.frames} frames, {1e3 * per_step:.1f} ms per frame; "
            f"last frame: kinetic energy {ke[-1]:.4f} J/kg, height {height[-1]:.3f} m"
        )
        top.plot(t, ke, label=name)
        bottom.plot(t, height, label=name)
    top.set_yscale("log")
    top.set_ylabel("kinetic energy (J/kg)")
    bottom.set_ylabel("height, 95th percentile (m)")
    bottom.set_xlabel("time (s)")
    top.legend()
    top.set_title("micelle's default box scene (8,000 particles)")
    fig.tight_layout()
    os.makedirs(os.path.dirname(a.out) or ".", exist_ok=True)
    fig.savefig(a.out, dpi=120)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
