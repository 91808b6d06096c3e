"""Run SPlisHSPlasH (the reference DFSPH) on frame 0 of a record, for side-by-side
comparisons with `micelle simulate --solver dfsph`. Optional tooling: micelle does not
depend on it.

    python3 -m venv /tmp/sphvenv && /tmp/sphvenv/bin/pip install "numpy<2" pysplishsplash==2.19.0 msgpack msgpack-numpy zstandard
    LD_PRELOAD=/lib/x86_64-linux-gnu/libGLdispatch.so.0 OMP_NUM_THREADS=2 \
        /tmp/sphvenv/bin/python scripts/splishsplash_run.py RECORD.msgpack.zst --frames 100 --out DIR \
        [--box assets/geometry/Box.obj] [--steps-per-frame 20] [--viscosity 0.01] [--no-divergence-solver]
        [--method dfsph|pbf] [--dt 0.001] [--gravity -9.81] [--xsph 0.0]

(The LD_PRELOAD works around the wheel's bundled libGLdispatch crashing on import
on headless Debian.) Settings are those of shared/reference/dfsph/README.md. Writes
DIR/<scene>_NN.msgpack.zst (frames 0..F, the record's box particles) and
DIR/<scene>.splishsplash.json with the wall-clock time per frame.
"""

import argparse
import gzip
import json
import os
import struct
import sys
import tempfile
import time

import msgpack
import msgpack_numpy
import numpy as np
import zstandard as zstd


def read_record(path):
    raw = zstd.ZstdDecompressor().decompress(open(path, "rb").read())
    return msgpack.unpackb(raw, raw=False, object_hook=msgpack_numpy.decode)


def write_bgeo(path, pos):
    """Classic (partio) BGEO with positions only."""
    out = bytearray(b"Bgeo") + b"V"
    out += struct.pack(">9i", 5, len(pos), 0, 0, 0, 0, 0, 0, 0)
    for p in pos:
        out += struct.pack(">4f", float(p[0]), float(p[1]), float(p[2]), 1.0)
    out += b"\x00\xff"
    with gzip.open(path, "wb") as f:
        f.write(bytes(out))


def scene_json(particle_file, box_obj, velocity, stop_at, viscosity, divergence, method=4, gravity=-9.81, dt=0.001, xsph=0.0):
    return {
        "Configuration": {
            "particleRadius": 0.025, "timeStepSize": dt, "cflMethod": 0, "cflFactor": 1,
            "cflMaxTimeStepSize": 0.005, "simulationMethod": method, "gravitation": [0, gravity, 0],
            "boundaryHandlingMethod": 0, "enableZSort": True, "numberOfStepsPerRenderUpdate": 1,
            "stopAt": stop_at,
            "DFSPH": {"minIterations": 2, "maxIterations": 100, "maxError": 0.01,
                      "maxIterationsV": 100, "maxErrorV": 0.1, "enableDivergenceSolver": divergence},
            "PBF": {"maxIterations": 100, "maxError": 0.01, "velocityUpdateMethod": 0},
        },
        "Materials": [{
            "id": "Fluid", "density0": 1000.0, "viscosityMethod": 2 if method == 4 else 0,
            "Bender and Koschier 2017": {"viscosity": viscosity, "viscoMaxIter": 200, "viscoMaxError": 0.05},
            "surfaceTensionMethod": 0, "vorticityMethod": 0, "dragMethod": 0, "elasticityMethod": 0,
            "XSPH": {"xsph": xsph, "xsphBoundary": 0.0},
        }],
        "RigidBodies": [{
            "geometryFile": box_obj, "translation": [0, 0, 0], "rotationAxis": [0, 1, 0],
            "rotationAngle": 0, "scale": [1, 1, 1], "isDynamic": False, "isWall": True,
            "samplingMode": 0, "mapInvert": True, "mapThickness": 0.0, "mapResolution": [64, 64, 64],
        }],
        "FluidModels": [{"particleFile": particle_file, "id": "Fluid", "translation": [0, 0, 0],
                         "scale": [1, 1, 1], "initialVelocity": [float(v) for v in velocity]}],
    }


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("record")
    ap.add_argument("--frames", type=int, default=100)
    ap.add_argument("--steps-per-frame", type=int, default=20, help="solver steps (of --dt) per output frame")
    ap.add_argument("--dt", type=float, default=0.001, help="solver step (s)")
    ap.add_argument("--method", choices=["dfsph", "pbf"], default="dfsph", help="SPlisHSPlasH's simulation method")
    ap.add_argument("--gravity", type=float, default=-9.81, help="gravity along y (m/s^2)")
    ap.add_argument("--xsph", type=float, default=0.0, help="XSPH viscosity coefficient (PBF)")
    ap.add_argument("--out", required=True)
    ap.add_argument("--viscosity", type=float, default=0.01, help="Bender & Koschier 2017 coefficient")
    ap.add_argument("--no-divergence-solver", action="store_true")
    ap.add_argument("--box", default=os.path.join(os.path.dirname(__file__), "..", "assets", "geometry", "Box.obj"))
    a = ap.parse_args()

    import pysplishsplash as sph

    f0 = read_record(a.record)[0]
    pos0, vel0 = f0["pos"], f0["vel"]
    uniform = np.abs(vel0 - vel0[0]).max() == 0
    os.makedirs(a.out, exist_ok=True)
    work = tempfile.mkdtemp(prefix="sph_")
    # One velocity per body goes in the scene (as DLF's generator does); anything
    # else is set particle by particle after the scene is loaded (below).
    write_bgeo(os.path.join(work, "fluid.bgeo"), pos0)
    scene_path = os.path.join(work, "scene.json")
    json.dump(scene_json("fluid.bgeo", os.path.abspath(a.box), vel0[0] if uniform else [0.0, 0.0, 0.0], a.frames * a.dt * a.steps_per_frame + 0.5 * a.dt, a.viscosity, not a.no_divergence_solver,
                         {"dfsph": 4, "pbf": 2}[a.method], a.gravity, a.dt, a.xsph), open(scene_path, "w"))

    base = sph.Exec.SimulatorBase()
    base.init(sceneFile=scene_path, useCache=False, outputDir=work, initialPause=False, useGui=False, stopAt=a.frames * a.dt * a.steps_per_frame + 0.5 * a.dt)
    frames = [(0, pos0.astype(np.float32), vel0.astype(np.float32))]
    wall = []
    steps = [0]
    clock = [time.perf_counter()]

    def state(fm, n):
        ids = np.array([fm.getParticleId(i) for i in range(n)])
        p = np.array([fm.getPosition(i) for i in range(n)], dtype=np.float32)
        v = np.array([fm.getVelocity(i) for i in range(n)], dtype=np.float32)
        order = np.argsort(ids)
        return p[order], v[order]

    def write_outputs(sim, n):
        scene = f0["scene_id"]
        chunks = [frames[0:51]] + [frames[i:i + 50] for i in range(51, len(frames), 50)]
        for idx, chunk in enumerate(chunks):
            docs = []
            for j, (k, p, v) in enumerate(chunk):
                d = {}
                if j == 0:
                    d["box"], d["box_normals"] = f0["box"], f0["box_normals"]
                d.update({"frame_id": np.int64(k), "scene_id": scene, "pos": p, "vel": v,
                          "m": np.full(len(p), 0.125, np.float32), "viscosity": np.full(len(p), 0.01, np.float32)})
                docs.append(d)
            data = msgpack.packb(docs, use_bin_type=True, default=msgpack_numpy.encode)
            open(os.path.join(a.out, f"{scene}_{idx:02d}.msgpack.zst"), "wb").write(zstd.ZstdCompressor(level=3).compress(data))
        boundary = sum(sim.getBoundaryModel(b).numberOfParticles() for b in range(sim.numberOfBoundaryModels()))
        json.dump({"seconds_per_frame": float(np.mean(wall)), "wall_s": wall, "fluid": int(n), "boundary_particles": int(boundary),
                   "omp_num_threads": os.environ.get("OMP_NUM_THREADS")}, open(os.path.join(a.out, f"{scene}.splishsplash.json"), "w"), indent=1)
        print(f"{scene}: {n} particles, {boundary} wall particles, {np.mean(wall):.3f} s/frame", file=sys.stderr)


    # SimulatorBase.run() does the deferred initialisation and calls this after
    # every solver step; every --steps-per-frame steps is one output frame.
    def after_step():
        steps[0] += 1
        if steps[0] % a.steps_per_frame == 0 and len(frames) <= a.frames:
            now = time.perf_counter()
            wall.append(now - clock[0])
            fm = sph.Simulation.getCurrent().getFluidModel(0)
            p, v = state(fm, fm.numActiveParticles())
            frames.append((len(frames), p, v))
            if len(frames) == a.frames + 1:
                write_outputs(sph.Simulation.getCurrent(), fm.numActiveParticles())
            clock[0] = time.perf_counter()

    base.setTimeStepCB(after_step)
    # SimulatorBase.run() is initSimulation() + runSimulation() + cleanup(). The
    # wheel ignores a `v` attribute of the particle file, so per-particle
    # velocities are set between the first two. It also crashes while tearing
    # down; the outputs are written from the callback as soon as the last frame is
    # in, before that.
    base.initSimulation()
    if not uniform:
        fm = sph.Simulation.getCurrent().getFluidModel(0)
        for i in range(fm.numActiveParticles()):
            fm.setVelocity(i, vel0[i].astype(np.float64))
    base.runSimulation()
    base.cleanup()



if __name__ == "__main__":
    main()
