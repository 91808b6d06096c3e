"""micelle.Simulator: stepping, state in and out, bad input, the GIL, Ctrl-C."""

import signal
import subprocess
import sys
import textwrap
import threading
import time
import tracemalloc

import numpy as np
import pytest

import micelle
from conftest import MODELS


@pytest.fixture(scope="module")
def sim():
    return micelle.Simulator("micelle", random=3, particles=600)


def test_steps_and_reports_its_state(sim):
    frame = sim.frame
    x0 = sim.positions
    assert x0.shape == (600, 3) and x0.dtype == np.float32 and len(sim) == 600
    assert sim.solver == "micelle" and sim.label == "micelle"
    sim.step()
    assert sim.frame == frame + 1
    assert sim.time == pytest.approx(sim.frame / 50, rel=1e-6)
    x1 = sim.positions
    # Falling fluid moves; the arrays handed out are the caller's own.
    assert np.abs(x1 - x0).max() > 0
    x1[:] = 0
    assert np.abs(sim.positions).max() > 0
    walls, normals = sim.walls
    assert walls.shape == normals.shape and walls.shape[1] == 3 and len(walls) > 1000
    p = sim.plausibility()
    assert p.outside == 0 and p.frame == sim.frame and p.kinetic_energy > 0
    assert isinstance(p, dict) and p["height_m"] == p.height_m


def test_run_calls_back_and_stops_when_told(sim):
    seen = []

    def every(s):
        seen.append(s.frame)
        return len(seen) < 3

    frame = sim.frame
    assert sim.run(10, callback=every) == 3
    assert seen == [frame + 1, frame + 2, frame + 3] and sim.frame == frame + 3
    assert sim.run(2) == 2 and sim.frame == frame + 5


def test_set_state_reads_float32_in_place_and_float64_once(sim):
    x, v = sim.positions, sim.velocities
    x[:, 1] += 0.05
    tracemalloc.start()
    sim.set_state(x, v)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    # No numpy copy of the (N, 3) arrays was made to read them.
    assert peak < x.nbytes // 2, peak
    assert np.array_equal(sim.positions, x)
    sim.set_state(x.astype(np.float64), v.astype(np.float64))
    assert np.array_equal(sim.positions, x)
    # A strided view and a list of triples read as well.
    wide = np.zeros((len(x), 6), np.float32)
    wide[:, ::2] = x
    sim.set_state(wide[:, ::2], v)
    assert np.array_equal(sim.positions, x)
    sim.set_state(x[:5].tolist(), v[:5].tolist())
    assert len(sim) == 5
    sim.set_state(x, v)
    assert len(sim) == len(x)


def test_bad_input_is_refused_and_leaves_the_state_unchanged(sim):
    x, v, frame = sim.positions, sim.velocities, sim.frame
    nan = x.copy()
    nan[7, 2] = np.nan
    cases = [
        ((x.astype(np.int64), v), micelle.DTypeError, "int64"),
        ((x.astype(np.float16), v), micelle.DTypeError, "float16"),
        ((x[:, :2], v), ValueError, "shape (N, 3)"),
        ((x, v[1:]), ValueError, f"{len(x)} positions but {len(x) - 1} velocities"),
        ((nan, v), ValueError, "particle 7's position is not finite"),
        (("x", v), micelle.DTypeError, "not <U1"),
        ((None, v), micelle.DTypeError, "not object"),
    ]
    for args, kind, words in cases:
        with pytest.raises(kind) as e:
            sim.set_state(*args)
        assert words in str(e.value), str(e.value)
        assert np.array_equal(sim.positions, x) and sim.frame == frame
    # A dtype error is bad input too.
    assert issubclass(micelle.DTypeError, ValueError) and issubclass(micelle.DTypeError, TypeError)
    with pytest.raises(ValueError, match="finite"):
        sim.set_gravity([0.0, float("inf"), 0.0])
    with pytest.raises(ValueError, match="length 3"):
        sim.set_gravity([0.0, -9.81])


def test_constructor_refuses_what_it_cannot_run(tmp_path):
    with pytest.raises(FileNotFoundError, match="none.safetensors"):
        micelle.Simulator("cconv", model=tmp_path / "none.safetensors", random=1, particles=100)
    with pytest.raises(ValueError, match="a cconv model, but --solver micelle"):
        micelle.Simulator("micelle", model=MODELS / "cconv-dlf.safetensors", random=1, particles=100)
    with pytest.raises(ValueError, match="rk2 only act on a Micelle model"):
        micelle.Simulator("cconv", rk2=True, random=1, particles=100)
    with pytest.raises(ValueError, match="no effect on solver='dfsph'"):
        micelle.Simulator("dfsph", precision="bf16", random=1, particles=100)
    with pytest.raises(ValueError, match="the solvers are dfsph, pbf, cconv, micelle, dpi"):
        micelle.Simulator("flip")
    with pytest.raises(ValueError, match="rk2_form='euler'"):
        micelle.Simulator("micelle", rk2=True, rk2_form="euler")
    with pytest.raises(ValueError, match="unknown precision"):
        micelle.Simulator("micelle", precision="f16")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(ValueError, match="bad.json: invalid scene JSON"):
        micelle.Simulator("dfsph", scene=bad)
    junk = tmp_path / "junk.safetensors"
    junk.write_bytes(b"not a model")
    with pytest.raises(ValueError, match="junk.safetensors"):
        micelle.Simulator("cconv", model=junk)


def test_an_exploding_step_raises_and_keeps_the_last_good_frame():
    sim = micelle.Simulator("dfsph", random=2, particles=300)
    sim.step()
    x, v = sim.positions, sim.velocities
    v[4] = [0.0, 5000.0, 0.0]
    sim.set_state(x, v)
    # DFSPH gives up on the particle (it leaves the container in one step).
    with pytest.raises(micelle.SimulationError, match="^frame 2: "):
        sim.step()
    assert sim.frame == 1
    assert np.array_equal(sim.positions, x) and np.array_equal(sim.velocities, v)
    # It steps on from there once the state is good again.
    v[4] = 0
    sim.set_state(x, v)
    sim.step()
    assert sim.frame == 2


def test_two_frames_per_call_and_gravity():
    def fall(gravity):
        sim = micelle.Simulator("micelle", random=5, particles=400, rk2=True)
        assert sim.label == "micelle+rk2"
        if gravity is not None:
            sim.set_gravity(gravity)
        v0 = sim.velocities[:, 1].mean()
        sim.run(4)
        return sim.velocities[:, 1].mean() - v0

    # 4 frames: up to g t = 0.78 m/s down (less where the fluid meets the
    # walls); without gravity, none.
    assert -0.8 < fall(None) < -0.3
    assert abs(fall([0.0, 0.0, 0.0])) < 0.05


def test_steps_release_the_gil():
    sim = micelle.Simulator("cconv", random=4, particles=2000)
    done = threading.Event()

    def roll():
        sim.run(10)
        done.set()

    t = threading.Thread(target=roll)
    count = 0
    t.start()
    start = time.perf_counter()
    while not done.is_set():
        count += 1
    elapsed = time.perf_counter() - start
    t.join()
    # The Python loop ran all the while: far more than one GIL switch
    # interval's worth (5 ms) of iterations per step.
    assert elapsed > 0.05 and count > 100_000 * elapsed, (count, elapsed)


def test_ctrl_c_interrupts_a_long_run():
    code = textwrap.dedent(
        """
        import micelle, sys
        sim = micelle.Simulator("cconv", random=1, particles=2000)
        print("ready", flush=True)
        try:
            sim.run(100000)
        except KeyboardInterrupt:
            print("interrupted at frame", sim.frame, flush=True)
            sys.exit(3)
        """
    )
    p = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "ready"
    time.sleep(1.0)
    p.send_signal(signal.SIGINT)
    out, _ = p.communicate(timeout=60)
    assert p.returncode == 3, out
    frame = int(out.split()[-1])
    assert 0 < frame < 100000


@pytest.mark.parametrize("solver, flags", [("micelle", ["--rk2"]), ("cconv", [])])
def test_a_rollout_equals_micelle_simulate_bit_for_bit(tmp_path, micelle_bin, solver, flags):
    from conftest import FIXTURES

    init = FIXTURES / "sim_0001_00_first3.msgpack.zst"
    out = tmp_path / "roll"
    subprocess.run(
        [micelle_bin, "simulate", "--solver", solver, *flags, "--init", str(init),
         "--frames", "6", "--out", str(out)],
        check=True, capture_output=True,
    )
    frames = [f for rec in sorted(out.glob("*.msgpack.zst")) for f in micelle.read_record(rec)]
    sim = micelle.Simulator(solver, init=init, rk2=bool(flags))
    for f in frames[1:]:
        sim.step()
        assert f["frame_id"] == sim.frame
        assert np.array_equal(sim.positions, f["pos"]) and np.array_equal(sim.velocities, f["vel"])
