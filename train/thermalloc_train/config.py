"""The config of §2 of the contract, stored as the `thermalloc.config` metadata."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field


@dataclass
class ThermalLocConfig:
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
        """Token grid after the backbone: five stride-2 stages, each ceil(n / 2) (both paddings
        give that with B0's odd kernels)."""
        h, w = self.input_height, self.input_width
        for _ in range(5):
            h, w = (h + 1) // 2, (w + 1) // 2
        return h, w
