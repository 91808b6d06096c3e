"""Type stubs of micelle's extension module (python/src/lib.rs). Use the
`micelle` package; its wrappers document each call."""

from os import PathLike
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

_Path = Union[str, PathLike[str]]
_Points = Union[npt.NDArray[np.float32], npt.NDArray[np.float64], Sequence[Sequence[float]]]

DLF_ZSTD_LEVEL: int

class SimulationError(RuntimeError):
    """A step failed: the rollout exploded or the solver gave up. The
    simulator keeps the last good frame."""

class Simulator:
    """A solver stepping a fluid in its container, one frame at a time."""

    def __init__(
        self,
        solver: str = "micelle",
        *,
        model: Optional[_Path] = None,
        scene: Optional[_Path] = None,
        init: Optional[_Path] = None,
        container: str = "Box.obj",
        random: Optional[int] = None,
        particles: int = 6000,
        rk2: bool = False,
        rk2_form: Optional[str] = None,
        relax: int = 0,
        project: bool = False,
        precision: str = "f32",
        exact_gridding: bool = False,
    ) -> None: ...
    def step(self) -> None:
        """Makes the next frame (SimulationError if it fails; the state stays
        at the last good frame)."""
    def run(self, frames: int, callback: Optional[Callable[[Any], Optional[bool]]] = None) -> int:
        """Makes `frames` frames, calling `callback(simulator)` after each (a
        callback returning False stops); Ctrl-C stops after the frame under
        way. Returns the frames made."""
    def time_steps(self, frames: int) -> float:
        """Seconds per step of `frames` steps made by Rust alone (what step()
        costs without Python)."""
    @property
    def positions(self) -> npt.NDArray[np.float32]:
        """(N, 3) positions (m), an array of the caller's own."""
    @property
    def velocities(self) -> npt.NDArray[np.float32]:
        """(N, 3) velocities (m/s), an array of the caller's own."""
    @property
    def walls(self) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        """The container's wall particles and their unit normals."""
    @property
    def frame(self) -> int:
        """Frames made since the start."""
    @property
    def time(self) -> float:
        """Simulated seconds since the start."""
    @property
    def fps(self) -> float:
        """Frames per second (the model's training frames for a network)."""
    @property
    def solver(self) -> str:
        """dfsph, pbf, cconv, micelle or dpi (dpi needs model=)."""
    @property
    def label(self) -> str:
        """The solver's label in summaries (micelle+rk2, ...)."""
    @property
    def scene_id(self) -> str:
        """The scene's name."""
    def __len__(self) -> int: ...
    def set_state(self, positions: _Points, velocities: _Points) -> None:
        """Replaces the fluid ((N, 3) float32 read in place, float64 converted
        once); refused with the state unchanged for another dtype or shape,
        unequal lengths or a non-finite value."""
    def set_gravity(self, gravity: Sequence[float]) -> None:
        """Gravity (m/s², three numbers) for the following steps."""
    def plausibility(self) -> Dict[str, Any]:
        """The plausibility numbers of the current frame."""

def read_record(path: str) -> List[Dict[str, Any]]: ...
def write_record(path: str, frames: List[Dict[str, Any]], level: int) -> None: ...
def evaluate(
    model: str,
    data: str,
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
) -> Dict[str, Any]: ...
def surface(
    positions: _Points,
    *,
    particle_radius: Optional[float] = None,
    smoothing_length: float = 2.0,
    cube_size: float = 0.5,
    iso: float = 0.6,
    normals: bool = False,
) -> Tuple[npt.NDArray[np.float32], npt.NDArray[np.uint32], Optional[npt.NDArray[np.float32]]]: ...
def generate(
    out: str,
    scenes: int,
    *,
    valid: int = 0,
    seed: int = 1,
    dataset: str = "6k",
    frames: Optional[int] = None,
    particles: Optional[int] = None,
) -> Dict[str, Any]: ...
