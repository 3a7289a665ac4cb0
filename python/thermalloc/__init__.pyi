import os
from typing import Any, Dict, Iterable, Iterator, List, Optional, Sequence, Tuple, Union

import numpy as np
import numpy.typing as npt

__version__: str

class ThermallocError(RuntimeError):
    """An error of the engine: a bad weights file, frame or adapter, or a GPU failure."""

class FrameTooLargeError(ThermallocError):
    """A frame of more pixels than `max_pixels` allows, refused before its pixels are allocated."""

DEFAULT_MAX_PIXELS: int

Frames = Union[
    npt.NDArray[np.uint8],
    npt.NDArray[np.uint16],
    Sequence[Union[npt.NDArray[np.uint8], npt.NDArray[np.uint16]]],
    Sequence[Union[str, "os.PathLike[str]"]],
]

class Engine:
    def __init__(
        self,
        weights: Union[str, "os.PathLike[str]"],
        backend: str = "gpu",
        adapter: Optional[str] = None,
        max_batch: int = 8,
        precision: str = "f32",
        adapter_index: Optional[int] = None,
        max_pixels: Optional[int] = None,
    ) -> None:
        """`adapter_index`: the adapter at that position of `adapters()` (not with `adapter`);
        `max_pixels`: the most pixels a frame may have (default `DEFAULT_MAX_PIXELS`)."""
    @property
    def capacity(self) -> int:
        """Frames per submission: `max_batch`, or fewer where the adapter's limits say so."""
    def filter(
        self, poses: npt.NDArray[np.float32], frames: Optional[Sequence[int]] = None
    ) -> npt.NDArray[np.float32]:
        """Poses (N, 7) smoothed by the causal pose filter in order; `frames`, increasing, are
        their frame numbers where frames are missing between them."""
    def infer(self, frames: Frames, filter: bool = False) -> npt.NDArray[np.float32]:
        """Poses of frames: (N, 7) float32, x, y, z, qw, qx, qy, qz; `filter` smooths them
        over the frames in order (the causal pose filter)."""
    def infer_files(
        self,
        paths: Sequence[Union[str, "os.PathLike[str]"]],
        filter: bool = False,
        image_topic: Optional[str] = None,
    ) -> npt.NDArray[np.float32]:
        """Poses of frame files, folders, FLIR recordings and bags (on `image_topic`)."""
    def stream(
        self,
        frames: Iterable[Any],
        max_batch: Optional[int] = None,
        drop_when_behind: bool = False,
        filter: bool = False,
    ) -> "PoseStream":
        """(index, pose) for each frame of an iterable (arrays or paths), in order, as each
        pose is ready; the engine is the stream's until it is exhausted or closed."""

def decode(
    data: bytes, name: str = "<bytes>", max_pixels: int = ...
) -> Union[npt.NDArray[np.uint8], npt.NDArray[np.uint16]]:
    """The pixels of PNG, TIFF, FFF or FLIR radiometric JPEG bytes, (H, W); `name` names them
    in errors; a header of more than `max_pixels` raises `FrameTooLargeError` at once."""

def load(
    path: Union[str, "os.PathLike[str]"], max_pixels: int = ...
) -> Union[npt.NDArray[np.uint8], npt.NDArray[np.uint16]]:
    """The pixels of a frame file (PNG, TIFF, a one-frame FLIR `.fff`, a radiometric JPEG)."""

class FrameRef:
    """One frame not yet decoded: where it is, its name and stamp; pickles to another process."""
    @property
    def name(self) -> str: ...
    @property
    def stamp(self) -> Optional[float]: ...
    def load(self, max_pixels: int = ...) -> Union[npt.NDArray[np.uint8], npt.NDArray[np.uint16]]: ...
    def to_json(self) -> str: ...
    @staticmethod
    def from_json(text: str) -> "FrameRef": ...

def open(
    inputs: Sequence[Union[str, "os.PathLike[str]"]], image_topic: Optional[str] = None
) -> List[FrameRef]:
    """The frames files, folders, FLIR recordings and bags hold, as the command line opens them."""

def frame_paths(
    inputs: Sequence[Union[str, "os.PathLike[str]"]], image_topic: Optional[str] = None
) -> List[str]:
    """The names of `open`'s frames (`rec.seq#0`, `run.mcap#0`, a file's path)."""

def adapters() -> List[Dict[str, Any]]:
    """This machine's adapters (index, name, backend, device_type), as `adapter_index` counts."""

class PoseStream(Iterator[Tuple[int, npt.NDArray[np.float32]]]):
    def __next__(self) -> Tuple[int, npt.NDArray[np.float32]]: ...
    def close(self) -> None:
        """Stops taking frames and gives the engine back."""
    @property
    def device(self) -> str:
        """The adapter's name, or the CPU reference."""
    @property
    def config(self) -> Dict[str, Any]:
        """§2 of the model contract, resolved."""
    def info(self) -> Dict[str, Any]:
        """What `thermalloc info` reports."""
