"""What a step costs from Python against the same step in Rust, side by side in
one run (issue 38): one Simulator per solver on the random 6K-box scene; rounds
alternate N steps called one by one from Python (`sim.step()`, each releasing
and taking back the GIL) with N steps looped in Rust (`sim.time_steps(N)`, the
same Stepper::step without Python between them), each round from the same
state (set_state), in alternating order, so that both make the same frames.

    python scripts/python_step_cost.py [--rounds 8] [--steps 10] [--seed 21]
"""

import argparse
import os
import platform
import statistics
import time

import micelle


def cpu_name():
    """The CPU's model name and its widest SIMD (/proc/cpuinfo on Linux)."""
    name, flags = platform.processor() or "unknown CPU", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    name = line.split(":", 1)[1].strip()
                elif line.startswith("flags"):
                    flags = set(line.split(":", 1)[1].split())
    except OSError:
        pass
    simd = [s for s, f in [("AMX", "amx_tile"), ("AVX-512", "avx512f"), ("BF16", "avx512_bf16"), ("AVX2", "avx2")] if f in flags]
    return f"{name} ({', '.join(simd) or 'no AVX2'}), {os.cpu_count()} threads"


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=24)
    ap.add_argument("--steps", type=int, default=10, help="steps per round (even: NN-RK2 pairs)")
    ap.add_argument("--seed", type=int, default=21)
    a = ap.parse_args()
    print(f"CPU: {cpu_name()}; {a.rounds} rounds of {a.steps} steps each way, 6,000 particles, f32")
    print(
        "| solver | Python ms/step (median) | Rust ms/step (median) | Python / Rust "
        "| Python (fastest round) | Rust (fastest round) | Python / Rust | rounds' ratios |"
    )
    print("|---|---:|---:|---:|---:|---:|---:|---:|")
    for solver, opts in [("cconv", {}), ("micelle", {}), ("micelle", {"rk2": True})]:
        sim = micelle.Simulator(solver, random=a.seed, particles=6000, **opts)
        sim.run(25)  # warm (buffers, thread pool), and into the splash
        x0, v0 = sim.positions, sim.velocities

        def from_python():
            sim.set_state(x0, v0)
            t = time.perf_counter()
            for _ in range(a.steps):
                sim.step()
            return (time.perf_counter() - t) / a.steps

        def from_rust():
            sim.set_state(x0, v0)
            return sim.time_steps(a.steps)

        py, rs = [], []
        for k in range(a.rounds):
            # The same frames both ways, in alternating order.
            if k % 2 == 0:
                py.append(from_python())
                rs.append(from_rust())
            else:
                rs.append(from_rust())
                py.append(from_python())
        p, r = statistics.median(py), statistics.median(rs)
        ratios = sorted(x / y for x, y in zip(py, rs))
        print(
            f"| {sim.label} | {1e3 * p:.2f} | {1e3 * r:.2f} | {p / r:.4f} "
            f"| {1e3 * min(py):.2f} | {1e3 * min(rs):.2f} | {min(py) / min(rs):.4f} "
            f"| {ratios[0]:.3f}–{ratios[-1]:.3f} |"
        )


if __name__ == "__main__":
    main()
