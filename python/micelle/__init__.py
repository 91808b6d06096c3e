"""micelle from Python: learned Lagrangian fluids (the Micelle net of Liu et al.,
AAAI 2023, and the CConv network of Ummenhofer et al., ICLR 2020), their
ground-truth solvers (DFSPH, PBF), DeepLagrangianFluids records, evaluation,
surface meshes and data sets, with numpy arrays in and out.

    import micelle
    sim = micelle.Simulator("micelle")          # the shipped model, the default box scene
    sim.run(100)
    x = sim.positions                           # (N, 3) float32

Arrays: positions and velocities are (N, 3) arrays of float32 (read in place)
or float64 (converted to float32 once, as they are read); any other dtype
raises DTypeError, any other shape ValueError. Arrays returned are the caller's
own: stepping the simulator does not change them.

Errors: ValueError for bad input (with the CLI's one-line message), OSError
for files (FileNotFoundError for a missing one), SimulationError when a step
fails (the simulator keeps the last good frame).

Long calls (steps, rollouts, evaluation, meshes, data sets) release the GIL.
The reference is docs/python.md in the repository.
"""

from __future__ import annotations

import os
from typing import Any, Dict, List, NamedTuple, Optional, Sequence, Union

import numpy as np

from . import _micelle
from ._micelle import SimulationError

__all__ = [
    "Simulator",
    "SimulationError",
    "DTypeError",
    "Record",
    "EvalResult",
    "Mesh",
    "read_record",
    "write_record",
    "evaluate",
    "surface",
    "generate",
    "DLF_ZSTD_LEVEL",
]

PathLike = Union[str, "os.PathLike[str]"]

#: zstd level of DeepLagrangianFluids' records (and of micelle's rollouts).
DLF_ZSTD_LEVEL: int = _micelle.DLF_ZSTD_LEVEL


class DTypeError(TypeError, ValueError):
    """An array of a dtype micelle does not read (bad input of the wrong type:
    both a TypeError and a ValueError)."""


class Record(dict):
    """A result of the library: a dict whose keys are also attributes
    (``r.err_n1_mm`` is ``r["err_n1_mm"]``), nested results alike."""

    def __getattr__(self, name: str) -> Any:
        try:
            return self[name]
        except KeyError:
            raise AttributeError(f"{type(self).__name__} has no field {name!r}") from None

    def __dir__(self) -> List[str]:
        return sorted(set(super().__dir__()) | set(self.keys()))


def _record(value: Any, cls: type = Record) -> Any:
    if isinstance(value, dict):
        return cls({k: _record(v) for k, v in value.items()})
    if isinstance(value, list):
        return [_record(v) for v in value]
    return value


class EvalResult(Record):
    """What ``micelle eval --json`` prints for a model on a data folder: the
    errors over every scene at the top (mm, distances times ``scale``), each
    scene's in ``per_scene``, the rollouts' plausibility beside the ground
    truth's, the rollout options, and the micelles of a Micelle net's calls."""

    model: str
    data: str
    scenes: int
    frames: int
    err_n1_mm: float
    err_n2_mm: float
    err_n1_near_walls_mm: float
    err_n1_interior_mm: float
    whole_seq_mm: float
    whole_seq_dlf_mm: float
    whole_seq_first_2s_mm: float
    whole_seq_after_2s_mm: float
    ms_per_frame: float
    left_box_frac: float
    exploded: List[List[Any]]
    per_scene: List[Record]
    plausibility: List[Record]
    scales: Optional[Record]
    micelle_stats: Optional[Record]
    frame_skip: int
    scale: float
    fps: float
    arch: str
    rk2: bool
    rk2_form: str
    precision: str


class Mesh(NamedTuple):
    """A surface mesh: vertices (V, 3) float32 (m), triangles (T, 3) uint32
    (indices into the vertices, counter-clockwise seen from outside), vertex
    normals (V, 3) float32 or None."""

    vertices: np.ndarray
    triangles: np.ndarray
    normals: Optional[np.ndarray]


class Simulator(_micelle.Simulator):
    """A solver stepping a fluid in its container, one frame at a time.

    ``Simulator(solver="micelle", *, model=None, scene=None, init=None,
    container="Box.obj", random=None, particles=6000, rk2=False,
    rk2_form=None, relax=0, project=False, precision="f32",
    exact_gridding=False)``

    - ``solver``: ``"dfsph"``, ``"pbf"``, ``"cconv"`` or ``"micelle"``.
    - ``model``: a ``.safetensors`` file of the learned solver (default: the
      shipped one, for ``scene="dambreak"`` the DamBreak's).
    - where it starts, one of: ``scene`` (a DeepLagrangianFluids scene file,
      or ``"dambreak"`` / ``"dambreak:SEED"``), ``init`` (frame 0 of a record,
      in the container mesh ``container``), ``random`` (the random 6K-box
      scene of that seed, ``particles`` particles); none: the built-in
      default box scene (8,000 particles).
    - ``rk2``: the Micelle net's NN-RK2, two frames per network call, in
      ``rk2_form`` ``"gravity"`` (default), ``"paper"`` or ``"accel"``, with
      ``relax`` passes of pressure relaxation on the frame between calls.
    - ``project``: project particles back into the box after every frame.
    - ``precision``: ``"f32"`` or ``"bf16"`` conv arithmetic.

    Options a solver would ignore are refused (ValueError), as the CLI refuses
    its flags.
    """

    def plausibility(self) -> Record:
        """The plausibility numbers of the current frame: kinetic energy
        (J/kg), 95th-percentile height above the floor (m), compression (%),
        particles outside the box, centre of mass."""
        return _record(super().plausibility())


def read_record(path: PathLike) -> List[Dict[str, Any]]:
    """The frames of a DeepLagrangianFluids record (``.msgpack.zst`` or plain
    ``.msgpack``), as dicts: ``pos``, ``vel`` (N, 3) float32, ``m``,
    ``viscosity`` (N,) float32 where stored, ``frame_id`` (int), ``scene_id``
    (str), ``box``, ``box_normals`` (M, 3) float32 in a file's first frame,
    and any other array the file holds, with its own dtype."""
    return _micelle.read_record(os.fspath(path))


def write_record(path: PathLike, frames: Sequence[Dict[str, Any]], level: int = DLF_ZSTD_LEVEL) -> None:
    """Writes frames (dicts as :func:`read_record` returns them) as one record
    file, atomically: zstd-compressed at ``level``, or the plain msgpack
    document when the name ends in ``.msgpack``. A record read and written
    back is byte-equal to a file micelle wrote (and, as plain msgpack, to
    DeepLagrangianFluids' own)."""
    _micelle.write_record(os.fspath(path), list(frames), level)


def evaluate(
    model: PathLike,
    data: PathLike,
    *,
    rk2: bool = False,
    rk2_form: Optional[str] = None,
    relax: int = 0,
    project: bool = False,
    precision: str = "f32",
    exact_gridding: bool = False,
    frame_skip: int = 5,
    scale: Optional[float] = None,
    scales: bool = False,
) -> EvalResult:
    """n+1, n+2 and whole-sequence errors of a model file on the ground-truth
    records of ``data`` (its ``valid/`` folder if it has one): the numbers of
    ``micelle eval --model MODEL --data DATA --json``, exactly."""
    r = _micelle.evaluate(
        os.fspath(model),
        os.fspath(data),
        rk2=rk2,
        rk2_form=rk2_form,
        relax=relax,
        project=project,
        precision=precision,
        exact_gridding=exact_gridding,
        frame_skip=frame_skip,
        scale=scale,
        scales=scales,
    )
    return _record(r, EvalResult)


def surface(
    positions: Any,
    *,
    particle_radius: Optional[float] = None,
    smoothing_length: float = 2.0,
    cube_size: float = 0.5,
    iso: float = 0.6,
    normals: bool = False,
) -> Mesh:
    """The fluid's surface mesh (splashsurf's marching cubes over an SPH colour
    field): ``particle_radius`` in m (default 0.025, DeepLagrangianFluids'),
    the smoothing length and the cube size in multiples of it, the iso value
    in multiples of the rest density."""
    v, t, n = _micelle.surface(
        positions,
        particle_radius=particle_radius,
        smoothing_length=smoothing_length,
        cube_size=cube_size,
        iso=iso,
        normals=normals,
    )
    return Mesh(v, t, n)


def generate(
    out: PathLike,
    scenes: int,
    *,
    valid: int = 0,
    seed: int = 1,
    dataset: str = "6k",
    frames: Optional[int] = None,
    particles: Optional[int] = None,
) -> Record:
    """A ground-truth data set, as ``micelle generate`` makes it: ``dataset``
    ``"6k"`` (random 6K-box scenes by DFSPH, 50 fps, 800 frames) or
    ``"dpi-dambreak"`` (PBF, 60 fps, 420 frames), records under ``out/train``
    and ``out/valid``. Resumable: complete scenes are kept."""
    return _record(
        _micelle.generate(
            os.fspath(out),
            scenes,
            valid=valid,
            seed=seed,
            dataset=dataset,
            frames=frames,
            particles=particles,
        )
    )

