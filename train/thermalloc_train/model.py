"""The ThermalLoc module of §3: torchvision EfficientNet-B0, the Shape-First bridge,
vit-pytorch's Transformer, mean pooling and two pose heads."""

from __future__ import annotations

import torch
import torchvision
from safetensors.torch import load_file, save_file
from safetensors import safe_open
from torch import nn
from vit_pytorch.vit import Transformer

from .config import ThermalLocConfig

CONFIG_KEY = "thermalloc.config"


class Backbone(nn.Module):
    """torchvision's efficientnet_b0().features, so the keys are `backbone.features.*`."""

    def __init__(self, pretrained: bool, bn_eps: float):
        super().__init__()
        # torchvision pads symmetrically; "tf_same" checkpoints come from timm's tf_ models or
        # efficientnet_pytorch, which the engine reads but this module does not build.
        weights = None
        if pretrained:
            # ImageNet weights when the user has them cached; nothing is downloaded otherwise.
            weights = torchvision.models.EfficientNet_B0_Weights.IMAGENET1K_V1
        self.features = torchvision.models.efficientnet_b0(weights=weights).features
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eps = bn_eps

    def forward(self, x):
        return self.features(x)


def _head(dim: int, hidden: int, outputs: int) -> nn.Module:
    if hidden == 0:
        return nn.Linear(dim, outputs)
    return nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, outputs))


class ThermalLoc(nn.Module):
    def __init__(self, cfg: ThermalLocConfig, pretrained: bool = False, dropout: float = 0.1):
        super().__init__()
        self.cfg = cfg
        h, w = cfg.grid()
        if cfg.padding != "symmetric":
            raise ValueError("ThermalLoc builds torchvision's backbone, which pads symmetrically")
        self.backbone = Backbone(pretrained, cfg.bn_eps)
        self.embed = nn.Linear(1280, cfg.dim)
        self.pos_embedding = nn.Parameter(torch.randn(1, h * w, cfg.dim))
        self.transformer = Transformer(cfg.dim, cfg.depth, cfg.heads, cfg.dim_head, cfg.mlp_dim, dropout)
        rotation_outputs = {"quaternion": 4, "log_quaternion": 3}[cfg.rotation]
        self.fc_position = _head(cfg.dim, cfg.head_hidden, 3)
        self.fc_rotation = _head(cfg.dim, cfg.head_hidden, rotation_outputs)

    def forward(self, x: torch.Tensor):
        """x: [B, 3, H, W] preprocessed. Returns the raw head outputs (position normalised)."""
        f = self.backbone(x)  # [B, 1280, h, w]
        tokens = f.flatten(2).transpose(1, 2)  # Shape-First: token n = y·w + x
        t = self.embed(tokens) + self.pos_embedding
        pooled = self.transformer(t).mean(dim=1)
        return self.fc_position(pooled), self.fc_rotation(pooled)

    def poses(self, x: torch.Tensor):
        """Metric positions [B, 3] and unit quaternions (w, x, y, z) with w >= 0, per §3."""
        pos, rot = self(x)
        std = torch.tensor(self.cfg.position_std, dtype=pos.dtype)
        mean = torch.tensor(self.cfg.position_mean, dtype=pos.dtype)
        return pos * std + mean, finish_rotation(rot, self.cfg.rotation)


def finish_rotation(rot: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "log_quaternion":
        angle = rot.norm(dim=-1, keepdim=True)
        safe = torch.where(angle == 0, torch.ones_like(angle), angle)
        q = torch.cat([torch.cos(angle), torch.sin(angle) * rot / safe], dim=-1)
        q = torch.where(angle == 0, torch.tensor([1.0, 0, 0, 0], dtype=rot.dtype).expand_as(q), q)
    else:
        q = rot
    length = q.norm(dim=-1, keepdim=True)
    identity = torch.tensor([1.0, 0, 0, 0], dtype=q.dtype).expand_as(q)
    unit = torch.where(length == 0, identity, q / torch.where(length == 0, torch.ones_like(length), length))
    sign = torch.where(unit[..., :1] < 0, -1.0, 1.0).to(q.dtype)
    return unit * sign


def save(model: ThermalLoc, path: str, dtype: torch.dtype = torch.float32) -> None:
    """The state_dict and the config, as the engine reads them (§1). Floating tensors are
    stored as `dtype` (f32, f16 or bf16); integer buffers as they are."""
    tensors = {}
    for k, v in model.state_dict().items():
        v = v.detach().contiguous()
        tensors[k] = v.to(dtype) if v.is_floating_point() else v
    save_file(tensors, path, metadata={CONFIG_KEY: model.cfg.to_json()})


def load(path: str, dropout: float = 0.1) -> ThermalLoc:
    with safe_open(path, framework="pt") as f:
        meta = f.metadata() or {}
    cfg = ThermalLocConfig.from_json(meta.get(CONFIG_KEY, "{}"))
    model = ThermalLoc(cfg, dropout=dropout)
    state = {k: v.float() if v.is_floating_point() else v for k, v in load_file(path).items()}
    model.load_state_dict(state, strict=True)
    return model
