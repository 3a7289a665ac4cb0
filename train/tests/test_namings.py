"""Checkpoints with the backbone of timm or efficientnet_pytorch (both paddings, both BN
epsilons) give the same poses in PyTorch and in the engine: the engine tells the namings apart
from the keys alone."""

import numpy as np
import pytest
import torch
from torch import nn

from conftest import random_frame, write_png
from test_exactness import TINY, engine_poses, randomise
from thermalloc_train import ThermalLoc, ThermalLocConfig, save
from thermalloc_train.data import read_frame
from thermalloc_train.preprocess import preprocess


class TimmBackbone(nn.Module):
    def __init__(self, name):
        super().__init__()
        import timm
        m = timm.create_model(name, pretrained=False)
        self.conv_stem, self.bn1, self.blocks, self.conv_head, self.bn2 = m.conv_stem, m.bn1, m.blocks, m.conv_head, m.bn2

    def forward(self, x):
        return self.bn2(self.conv_head(self.blocks(self.bn1(self.conv_stem(x)))))


class EfficientNetPytorchBackbone(nn.Module):
    def __init__(self, image_size):
        super().__init__()
        from efficientnet_pytorch import EfficientNet
        self.model = EfficientNet.from_name("efficientnet-b0", image_size=image_size)

    def forward(self, x):
        return self.model.extract_features(x)

    def state_dict(self, *args, **kwargs):
        # Its keys without the wrapper's "model.": backbone._conv_stem.weight, …
        return self.model.state_dict(*args, **kwargs)


@pytest.mark.parametrize("variant", ["timm", "timm_tf", "efficientnet_pytorch"])
def test_other_backbone_namings(tmp_path, thermalloc_bin, variant):
    torch.manual_seed(5)
    tf = variant != "timm"
    cfg = ThermalLocConfig(**TINY, padding="tf_same" if tf else "symmetric", bn_eps=1e-3 if tf else 1e-5)
    model = ThermalLoc(ThermalLocConfig(**TINY))
    model.cfg = cfg
    if variant == "efficientnet_pytorch":
        backbone = EfficientNetPytorchBackbone((cfg.input_height, cfg.input_width))
    else:
        backbone = TimmBackbone("tf_efficientnet_b0" if tf else "efficientnet_b0")
    for m in backbone.modules():
        if isinstance(m, nn.BatchNorm2d):
            m.eps = cfg.bn_eps
    model.backbone = backbone
    randomise(model, torch.Generator().manual_seed(6))
    model.eval()
    state = {("backbone." + k if not k.startswith(("embed", "pos_", "transformer", "fc_")) else k): v
             for k, v in _flat_state(model).items()}
    weights = str(tmp_path / f"{variant}.safetensors")
    from safetensors.torch import save_file
    save_file({k: v.contiguous() for k, v in state.items()}, weights, metadata={"thermalloc.config": cfg.to_json()})
    rng = np.random.default_rng(7)
    frames = [write_png(str(tmp_path / f"f{i}.png"), random_frame(rng, h, w, s))
              for i, (h, w, s) in enumerate([(64, 96, True), (71, 103, False)])]
    with torch.no_grad():
        x = torch.stack([preprocess(read_frame(f), cfg, torch.float64) for f in frames])
        pos, quat = model.double().poses(x)
    want = torch.cat([pos, quat], dim=1).numpy()
    assert np.ptp(want[:, 0]) > 1e-3, want
    for backend in ["cpu", "gpu"]:
        got = engine_poses(thermalloc_bin, weights, frames, backend)
        assert np.max(np.abs(got[:, :3] - want[:, :3]) / np.maximum(1.0, np.abs(want[:, :3]))) < 1e-4, (backend, got, want)
        assert np.max(np.abs(got[:, 3:] - want[:, 3:])) < 1e-4, (backend, got, want)


def _flat_state(model):
    """The model's state_dict with the backbone's own key names under it."""
    out = {}
    for name, child in model.named_children():
        for k, v in child.state_dict().items():
            out[f"{name}.{k}" if name != "backbone" else k] = v
    out["pos_embedding"] = model.pos_embedding.detach()
    return out
