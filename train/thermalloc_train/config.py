"""The config of §2 and §6 of the contract, stored as the `thermalloc.config` metadata."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field


SYSTEMS = {
    "architecture": ("thermalloc", "posenet", "atloc"),
    "backbone": ("efficientnet_b0", "resnet18", "resnet34"),
    "bridge": ("shape_first", "patch_first", "pooled", "none"),
}


@dataclass
class ThermalLocConfig:
    architecture: str = "thermalloc"
    # None: the architecture's default (efficientnet_b0 for thermalloc, resnet34 otherwise).
    backbone: object = None
    bridge: str = "shape_first"
    patch_size: list = field(default_factory=lambda: [3, 3])
    feat_dim: int = 2048
    input_height: int = 270
    input_width: int = 480
    padding: str = "symmetric"
    bn_eps: float = 1e-5
    dim: int = 512
    depth: int = 6
    heads: int = 8
    dim_head: int = 64
    mlp_dim: int = 1024
    head_hidden: int = 256
    rotation: str = "quaternion"
    position_mean: list = field(default_factory=lambda: [0.0, 0.0, 0.0])
    position_std: list = field(default_factory=lambda: [1.0, 1.0, 1.0])
    pixel_mean: list = field(default_factory=lambda: [0.485, 0.456, 0.406])
    pixel_std: list = field(default_factory=lambda: [0.229, 0.224, 0.225])
    raw_range: object = "minmax"
    contrast: float = 1.0
    brightness: float = 0.0
    sharpen: float = 1.0
    sigma: float = 1.0

    def __post_init__(self):
        for name, allowed in SYSTEMS.items():
            value = getattr(self, name)
            if value is not None and value not in allowed:
                raise ValueError(f"config field {name}: expected one of {allowed}, found {value!r}")
        if self.backbone is None:
            self.backbone = "efficientnet_b0" if self.architecture == "thermalloc" else "resnet34"
        if self.baseline:
            # PoseNet and AtLoc regress a log quaternion whatever `rotation` says (§6).
            self.rotation = "log_quaternion"

    @property
    def baseline(self) -> bool:
        """PoseNet or AtLoc: a ResNet, a feature Linear, fc_xyz and fc_wpqr."""
        return self.architecture != "thermalloc"

    @property
    def transformer(self) -> bool:
        return not self.baseline and self.bridge != "none"

    @property
    def channels(self) -> int:
        """The backbone's output channels."""
        return 1280 if self.backbone == "efficientnet_b0" else 512

    def tokens(self) -> int:
        h, w = self.grid()
        return {"patch_first": (h // self.patch_size[0]) * (w // self.patch_size[1]), "pooled": 1}.get(
            self.bridge, h * w)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "ThermalLocConfig":
        values = json.loads(text)
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(values) - known
        if unknown:
            raise ValueError(f"unknown config fields {sorted(unknown)}")
        return cls(**values)

    @property
    def inner(self) -> int:
        return self.heads * self.dim_head

    def grid(self) -> tuple[int, int]:
        """Feature map after the backbone: five stride-2 stages, each ceil(n / 2) (both B0
        paddings give that with its odd kernels; so do the ResNet's convs and max-pool)."""
        h, w = self.input_height, self.input_width
        for _ in range(5):
            h, w = (h + 1) // 2, (w + 1) // 2
        return h, w
