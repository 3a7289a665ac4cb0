"""ThermalLoc in PyTorch, to the letter of thermalloc's model contract (shared/spec/model.md).

Train with `python -m thermalloc_train fit ...`, export with `save`, run the file with the
`thermalloc` engine unchanged.
"""

from .config import ThermalLocConfig
from .model import PoseNet, ThermalLoc, build, save, load
from .loss import ThermalLocLoss, log_quaternion

__all__ = ["ThermalLocConfig", "ThermalLoc", "PoseNet", "build", "save", "load", "ThermalLocLoss", "log_quaternion"]
