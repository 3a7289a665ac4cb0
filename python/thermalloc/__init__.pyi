import os
from typing import Any, Dict, Optional, Sequence, Union

import numpy as np
import numpy.typing as npt

__version__: str

class ThermallocError(RuntimeError):
    """An error of the engine: a bad weights file, frame or adapter, or a GPU failure."""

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
    ) -> None: ...
    def infer(self, frames: Frames) -> npt.NDArray[np.float32]:
        """Poses of frames: (N, 7) float32, x, y, z, qw, qx, qy, qz."""
    def infer_files(
        self, paths: Sequence[Union[str, "os.PathLike[str]"]]
    ) -> npt.NDArray[np.float32]:
        """Poses of PNG or TIFF files."""
    @property
    def device(self) -> str:
        """The adapter's name, or the CPU reference."""
    @property
    def config(self) -> Dict[str, Any]:
        """§2 of the model contract, resolved."""
    def info(self) -> Dict[str, Any]:
        """What `thermalloc info` reports."""
