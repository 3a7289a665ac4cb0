"""The modules of the contract: ThermalLoc (§3: torchvision EfficientNet-B0, the Shape-First
bridge, vit-pytorch's Transformer, mean pooling, two pose heads) with §6's other backbones
(torchvision's ResNet-18/34) and bridges (Patch-First, pooled, none), and the baselines PoseNet
(MapNet's code) and AtLoc."""

from __future__ import annotations

import torch
import torchvision
from safetensors.torch import load_file, save_file
from safetensors import safe_open
from torch import nn
from torch.nn import functional as F
from vit_pytorch.vit import ViT, Transformer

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


def _resnet(name: str, pretrained: bool, bn_eps: float) -> nn.Module:
    """torchvision's resnet18/34, ImageNet weights when cached and asked for."""
    weights = None
    if pretrained:
        weights = {"resnet18": torchvision.models.ResNet18_Weights,
                   "resnet34": torchvision.models.ResNet34_Weights}[name].IMAGENET1K_V1
    net = getattr(torchvision.models, name)(weights=weights)
    for m in net.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eps = bn_eps
    return net


class ResNetBackbone(nn.Module):
    """torchvision's ResNet without avgpool and fc (§6), so the keys are `backbone.conv1`,
    `backbone.layer1.0.conv1`, …"""

    def __init__(self, name: str, pretrained: bool, bn_eps: float):
        super().__init__()
        net = _resnet(name, pretrained, bn_eps)
        self.conv1, self.bn1, self.relu, self.maxpool = net.conv1, net.bn1, net.relu, net.maxpool
        self.layer1, self.layer2, self.layer3, self.layer4 = net.layer1, net.layer2, net.layer3, net.layer4

    def forward(self, x):
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        return self.layer4(self.layer3(self.layer2(self.layer1(x))))


def make_backbone(cfg: ThermalLocConfig, pretrained: bool) -> nn.Module:
    if cfg.backbone == "efficientnet_b0":
        return Backbone(pretrained, cfg.bn_eps)
    return ResNetBackbone(cfg.backbone, pretrained, cfg.bn_eps)


def _head(dim: int, hidden: int, outputs: int) -> nn.Module:
    if hidden == 0:
        return nn.Linear(dim, outputs)
    return nn.Sequential(nn.Linear(dim, hidden), nn.GELU(), nn.Linear(hidden, outputs))


class PoseModel(nn.Module):
    """What every system shares: `forward` gives the raw head outputs (position normalised),
    `poses` the metric positions and unit quaternions of §3."""

    def poses(self, x: torch.Tensor):
        """Metric positions [B, 3] and unit quaternions (w, x, y, z) with w >= 0, per §3."""
        pos, rot = self(x)
        std = pos.new_tensor(self.cfg.position_std)
        mean = pos.new_tensor(self.cfg.position_mean)
        return pos * std + mean, finish_rotation(rot, self.cfg.rotation)


class ThermalLoc(PoseModel):
    """§3, with §6's backbones (`backbone`) and bridges (`bridge`)."""

    def __init__(self, cfg: ThermalLocConfig, pretrained: bool = False, dropout: float = 0.1):
        super().__init__()
        if cfg.baseline:
            raise ValueError(f"{cfg.architecture} is built by PoseNet, not ThermalLoc")
        self.cfg = cfg
        h, w = cfg.grid()
        if cfg.padding != "symmetric":
            raise ValueError("ThermalLoc builds torchvision's backbone, which pads symmetrically")
        self.backbone = make_backbone(cfg, pretrained)
        if cfg.bridge == "patch_first":
            p1, p2 = cfg.patch_size
            if h % p1 or w % p2:
                raise ValueError(f"config field patch_size: {cfg.patch_size} does not divide the {h}×{w} feature map")
            # vit-pytorch's own patch embedding: Rearrange, LayerNorm, Linear, LayerNorm.
            self.to_patch_embedding = ViT(image_size=(h, w), patch_size=(p1, p2), num_classes=0, dim=cfg.dim,
                                          depth=1, heads=1, mlp_dim=1, channels=cfg.channels,
                                          dim_head=1).to_patch_embedding
        elif cfg.bridge in ("shape_first", "pooled"):
            self.embed = nn.Linear(cfg.channels, cfg.dim)
        head_in = cfg.channels
        if cfg.transformer:
            self.pos_embedding = nn.Parameter(torch.randn(1, cfg.tokens(), cfg.dim))
            self.transformer = Transformer(cfg.dim, cfg.depth, cfg.heads, cfg.dim_head, cfg.mlp_dim, dropout)
            head_in = cfg.dim
        rotation_outputs = {"quaternion": 4, "log_quaternion": 3}[cfg.rotation]
        self.fc_position = _head(head_in, cfg.head_hidden, 3)
        self.fc_rotation = _head(head_in, cfg.head_hidden, rotation_outputs)

    def pooled(self, x: torch.Tensor) -> torch.Tensor:
        """The vector the heads read, [B, dim] (or [B, C] without a transformer)."""
        f = self.backbone(x)  # [B, C, h, w]
        bridge = self.cfg.bridge
        if bridge == "none":
            return f.mean(dim=(2, 3))
        if bridge == "shape_first":
            t = self.embed(f.flatten(2).transpose(1, 2))  # token n = y·w + x
        elif bridge == "pooled":
            t = self.embed(f.mean(dim=(2, 3)))[:, None]  # one token per observation
        else:
            t = self.to_patch_embedding(f)
        return self.transformer(t + self.pos_embedding).mean(dim=1)

    def forward(self, x: torch.Tensor):
        """x: [B, 3, H, W] preprocessed. Returns the raw head outputs (position normalised)."""
        pooled = self.pooled(x)
        return self.fc_position(pooled), self.fc_rotation(pooled)


class AttentionBlock(nn.Module):
    """AtLoc's attention on a feature vector: softmax(φ·θᵀ)·g through W, plus the input."""

    def __init__(self, channels: int):
        super().__init__()
        self.g = nn.Linear(channels, channels // 8)
        self.theta = nn.Linear(channels, channels // 8)
        self.phi = nn.Linear(channels, channels // 8)
        self.W = nn.Linear(channels // 8, channels)

    def forward(self, x):
        b, d = x.shape
        g = self.g(x).view(b, d // 8, 1)
        theta = self.theta(x).view(b, d // 8, 1).permute(0, 2, 1)
        phi = self.phi(x).view(b, d // 8, 1)
        f = F.softmax(torch.matmul(phi, theta), dim=-1)
        y = torch.matmul(f, g).view(b, d // 8)
        return self.W(y) + x


class PoseNet(PoseModel):
    """PoseNet as MapNet's code builds it (a MapNet network at inference) and, with `att`,
    single-image AtLoc: a torchvision ResNet as `feature_extractor` whose avgpool is global and
    whose fc gives feat_dim, ReLU, [attention], dropout, `fc_xyz` and `fc_wpqr` (log q)."""

    def __init__(self, cfg: ThermalLocConfig, pretrained: bool = False, dropout: float = 0.5):
        super().__init__()
        if not cfg.baseline:
            raise ValueError("PoseNet builds the posenet and atloc architectures")
        if not cfg.backbone.startswith("resnet"):
            raise ValueError(f"config field backbone: {cfg.architecture} runs on a ResNet, not {cfg.backbone}")
        if cfg.architecture == "atloc" and cfg.feat_dim % 8:
            raise ValueError(f"config field feat_dim: {cfg.feat_dim} is not a multiple of 8")
        self.cfg = cfg
        self.dropout = dropout
        self.feature_extractor = _resnet(cfg.backbone, pretrained, cfg.bn_eps)
        self.feature_extractor.avgpool = nn.AdaptiveAvgPool2d(1)
        self.feature_extractor.fc = nn.Linear(self.feature_extractor.fc.in_features, cfg.feat_dim)
        if cfg.architecture == "atloc":
            self.att = AttentionBlock(cfg.feat_dim)
        self.fc_xyz = nn.Linear(cfg.feat_dim, 3)
        self.fc_wpqr = nn.Linear(cfg.feat_dim, 3)

    def forward(self, x: torch.Tensor):
        x = F.relu(self.feature_extractor(x))
        if hasattr(self, "att"):
            x = self.att(x)
        x = F.dropout(x, p=self.dropout, training=self.training)
        return self.fc_xyz(x), self.fc_wpqr(x)


def build(cfg: ThermalLocConfig, pretrained: bool = False, dropout: float = 0.1) -> PoseModel:
    """The module the config names (§6 `architecture`)."""
    if cfg.baseline:
        return PoseNet(cfg, pretrained, dropout)
    return ThermalLoc(cfg, pretrained, dropout)


def finish_rotation(rot: torch.Tensor, kind: str) -> torch.Tensor:
    if kind == "log_quaternion":
        angle = rot.norm(dim=-1, keepdim=True)
        safe = torch.where(angle == 0, torch.ones_like(angle), angle)
        q = torch.cat([torch.cos(angle), torch.sin(angle) * rot / safe], dim=-1)
        q = torch.where(angle == 0, rot.new_tensor([1.0, 0, 0, 0]).expand_as(q), q)
    else:
        q = rot
    length = q.norm(dim=-1, keepdim=True)
    identity = q.new_tensor([1.0, 0, 0, 0]).expand_as(q)
    unit = torch.where(length == 0, identity, q / torch.where(length == 0, torch.ones_like(length), length))
    sign = torch.where(unit[..., :1] < 0, -1.0, 1.0).to(q.dtype)
    return unit * sign


def save(model: PoseModel, path: str, dtype: torch.dtype = torch.float32) -> None:
    """The state_dict and the config, as the engine reads them (§1). Floating tensors are
    stored as `dtype` (f32, f16 or bf16); integer buffers as they are."""
    tensors = {}
    for k, v in model.state_dict().items():
        v = v.detach().contiguous()
        tensors[k] = v.to(dtype) if v.is_floating_point() else v
    save_file(tensors, path, metadata={CONFIG_KEY: model.cfg.to_json()})


def load(path: str, dropout: float = 0.1) -> PoseModel:
    """The module of a weights file, as strict as the engine (§1) and no stricter: a missing
    tensor or a wrong shape is an error; keys the model does not use (a classifier) and a
    missing `num_batches_tracked` are not. The unused keys are in `model.unused_keys`."""
    with safe_open(path, framework="pt") as f:
        meta = f.metadata() or {}
    cfg = ThermalLocConfig.from_json(meta.get(CONFIG_KEY, "{}"))
    model = build(cfg, dropout=dropout)
    state = {k: v.float() if v.is_floating_point() else v for k, v in load_file(path).items()}
    # MapNet's wrapper names every key `mapnet.…`.
    if cfg.baseline and any(k.startswith("mapnet.") for k in state):
        state = {k.removeprefix("mapnet."): v for k, v in state.items()}
    own = model.state_dict()
    missing = [k for k in own if k not in state and not k.endswith("num_batches_tracked")]
    if missing:
        raise KeyError(f"{path}: missing tensor {missing[0]!r} (expected shape "
                       f"{list(own[missing[0]].shape)}), and {len(missing) - 1} more")
    model.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False)
    model.unused_keys = sorted(k for k in state if k not in own)
    return model
