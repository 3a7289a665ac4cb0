"""A randomly initialised model of every system (§3, §6) saved by `save` gives the same poses in
PyTorch (eval, float64) and in `thermalloc infer` on the GPU and the CPU backends."""

import csv
import io
import json
import subprocess

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from conftest import random_frame, write_png
from thermalloc_train import ThermalLocConfig, build, save
from thermalloc_train.data import read_frame
from thermalloc_train.preprocess import preprocess

TINY = dict(input_height=64, input_width=96, dim=32, depth=2, heads=2, dim_head=16, mlp_dim=64, head_hidden=16,
            position_mean=[10.0, -5.0, 2.0], position_std=[50.0, 30.0, 5.0], contrast=1.2, brightness=-10.0)


def randomise(model, generator):
    """Weights whose outputs depend on the input, as a trained net's do: a fresh torchvision
    B0 with (0, 1) BN statistics gives nearly the same pose for every frame, which would make
    the comparison weak. Convs get variance-preserving uniform weights (the SE gates and BN get
    plausible values), and the position embedding is scaled down."""
    with torch.no_grad():
        for name, m in model.named_modules():
            if isinstance(m, torch.nn.Conv2d):
                fan_in = m.in_channels // m.groups * m.kernel_size[0] * m.kernel_size[1]
                gain = 1.0 if (m.out_channels < m.in_channels or m.in_channels == 3) else 1.5
                if name.endswith("conv2") or "downsample" in name:
                    # A BasicBlock's branch kept below its shortcut, so 16 blocks stay bounded.
                    gain = 0.5 if name.endswith("conv2") else 1.0
                m.weight.uniform_(-1, 1, generator=generator).mul_(gain * (3.0 / fan_in) ** 0.5)
                if m.bias is not None:
                    lo = 0.5 if name.endswith(("fc2", "conv_expand", "_se_expand")) else -0.1
                    m.bias.uniform_(lo, lo + 1.0 if lo > 0 else 0.1, generator=generator)
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.1, 0.1, generator=generator)
                m.running_var.uniform_(0.5, 1.5, generator=generator)
                m.weight.uniform_(0.8, 1.2, generator=generator)
                m.bias.uniform_(-0.1, 0.1, generator=generator)
        if hasattr(model, "pos_embedding"):
            model.pos_embedding.mul_(0.5)


def engine_poses(binary, weights, frames, backend, args=()):
    out = subprocess.run([binary, "infer", "--weights", weights, "--backend", backend, *args, *frames],
                         check=True, capture_output=True, text=True).stdout
    rows = list(csv.reader(io.StringIO(out)))
    assert rows[0] == ["frame", "x", "y", "z", "qw", "qx", "qy", "qz"]
    return np.array([[float(v) for v in r[1:]] for r in rows[1:]])


@pytest.mark.parametrize("name,fields,sizes", [
    ("tiny", TINY, [(64, 96, False), (80, 120, True), (53, 77, True)]),
    # Table III's depths: every depth >= 1 runs.
    ("depth1", {**TINY, "depth": 1}, [(64, 96, False), (53, 77, True)]),
    ("depth3", {**TINY, "depth": 3}, [(64, 96, True), (80, 120, False)]),
    ("default", {}, [(270, 480, True), (300, 500, False)]),
    # §6's systems: Tables II, IV and V.
    ("resnet18", {**TINY, "backbone": "resnet18"}, [(64, 96, True), (53, 77, False)]),
    ("resnet34", {**TINY, "backbone": "resnet34"}, [(64, 96, True), (80, 120, False)]),
    ("patch_first", {**TINY, "bridge": "patch_first", "patch_size": [2, 3], "input_height": 128, "input_width": 192},
     [(128, 192, True), (100, 150, False)]),
    ("patch_first_resnet", {**TINY, "bridge": "patch_first", "backbone": "resnet18", "patch_size": [1, 3]},
     [(64, 96, True), (70, 90, False)]),
    ("pooled", {**TINY, "bridge": "pooled"}, [(64, 96, True), (53, 77, False)]),
    ("none", {**TINY, "bridge": "none"}, [(64, 96, True), (53, 77, False)]),
    ("posenet", {**TINY, "architecture": "posenet", "feat_dim": 64}, [(64, 96, True), (53, 77, False)]),
    ("atloc", {**TINY, "architecture": "atloc", "backbone": "resnet18", "feat_dim": 64},
     [(64, 96, True), (80, 120, False)]),
])
def test_pytorch_and_engine_agree(tmp_path, thermalloc_bin, name, fields, sizes):
    torch.manual_seed(1)
    cfg = ThermalLocConfig(**fields)
    model = build(cfg)
    randomise(model, torch.Generator().manual_seed(2))
    model.eval()
    weights = str(tmp_path / f"{name}.safetensors")
    save(model, weights)
    # `info` counts the parameters as PyTorch does (BN statistics are buffers).
    info = subprocess.run([thermalloc_bin, "info", "--weights", weights], check=True, capture_output=True,
                          text=True).stdout
    total = int(info.split("parameters:")[1].split("total ")[1].split()[0])
    assert total == sum(p.numel() for p in model.parameters()), info
    rng = np.random.default_rng(3)
    frames = [write_png(str(tmp_path / f"f{i}.png"), random_frame(rng, h, w, s)) for i, (h, w, s) in enumerate(sizes)]
    with torch.no_grad():
        m64 = model.double()
        x = torch.stack([preprocess(read_frame(f), cfg, torch.float64) for f in frames])
        pos, quat = m64.poses(x)
    want = torch.cat([pos, quat], dim=1).numpy()
    # The frames give different poses: the check is not between constants.
    assert np.ptp(want[:, 0]) > 1e-3, want
    for backend in ["cpu", "gpu"]:
        got = engine_poses(thermalloc_bin, weights, frames, backend)
        scale = np.maximum(1.0, np.abs(want[:, :3]))
        assert np.max(np.abs(got[:, :3] - want[:, :3]) / scale) < 5e-5, (backend, got, want)
        assert np.max(np.abs(got[:, 3:] - want[:, 3:])) < 5e-5, (backend, got, want)


class MapNet(torch.nn.Module):
    """MapNet's wrapper as its authors' code has it: the PoseNet under `mapnet`, so every key of
    its checkpoint starts with `mapnet.`."""

    def __init__(self, posenet):
        super().__init__()
        self.mapnet = posenet


def test_a_mapnet_checkpoint_runs_with_its_prefix(tmp_path, thermalloc_bin):
    torch.manual_seed(4)
    cfg = ThermalLocConfig(**{**TINY, "architecture": "posenet", "backbone": "resnet18", "feat_dim": 32})
    posenet = build(cfg)
    randomise(posenet, torch.Generator().manual_seed(5))
    wrapped = MapNet(posenet).eval()
    assert all(k.startswith("mapnet.") for k in wrapped.state_dict())
    weights = str(tmp_path / "mapnet.safetensors")
    save_file({k: v.contiguous() for k, v in wrapped.state_dict().items()}, weights,
              metadata={"thermalloc.config": cfg.to_json()})
    assert all(k.startswith("mapnet.") for k in load_file(weights))
    rng = np.random.default_rng(6)
    frames = [write_png(str(tmp_path / f"m{i}.png"), random_frame(rng, 64, 96, i % 2 == 0)) for i in range(2)]
    with torch.no_grad():
        x = torch.stack([preprocess(read_frame(f), cfg, torch.float64) for f in frames])
        pos, quat = posenet.double().poses(x)
    want = torch.cat([pos, quat], dim=1).numpy()
    for backend in ["cpu", "gpu"]:
        got = engine_poses(thermalloc_bin, weights, frames, backend)
        assert np.max(np.abs(got - want) / np.maximum(1.0, np.abs(want))) < 5e-5, (backend, got, want)


def _errors(got, want, cfg):
    """Largest position error over position_std, and largest quaternion component error."""
    std = np.array(cfg.position_std)
    return np.max(np.abs(got[:, :3] - want[:, :3]) / std), np.max(np.abs(got[:, 3:] - want[:, 3:]))


# How much further from float64 than PyTorch in the same precision the engine may be. Both sit a
# few units of f32's last place from float64 here: the output's own rounding (what the f64
# reference loses when printed as f32) is the floor under PyTorch's error.
FIDELITY_FACTOR = 2.0


@pytest.mark.parametrize("name,fields,sizes", [
    # The case: 64×96 with contrast, brightness and sharpening, frames of other sizes.
    ("sharpened", {"input_height": 64, "input_width": 96, "contrast": 1.2, "brightness": -10.0, "sharpen": 1.0,
                   "sigma": 1.0}, [(64, 96, False), (80, 120, True), (53, 77, True), (100, 150, True)]),
    ("tiny", TINY, [(64, 96, True), (80, 120, False), (53, 77, True)]),
])
def test_engine_is_about_as_close_to_float64_as_pytorch(tmp_path, thermalloc_bin, name, fields, sizes, monkeypatch):
    from thermalloc_train import load

    monkeypatch.setenv("THERMALLOC_TUNE", "off")
    weights = str(tmp_path / f"{name}.safetensors")
    subprocess.run([thermalloc_bin, "fixtures", "--config", json.dumps(fields), "--name", name, "--out",
                    str(tmp_path)], check=True, capture_output=True)
    cfg = load(weights).cfg
    rng = np.random.default_rng(7)
    frames = [write_png(str(tmp_path / f"{name}{i}.png"), random_frame(rng, h, w, s)) for i, (h, w, s) in enumerate(sizes)]
    raws = [read_frame(f) for f in frames]

    def pytorch(dtype):
        model = load(weights).to(dtype).eval()
        with torch.no_grad():
            pos, quat = model.poses(torch.stack([preprocess(r, cfg, dtype) for r in raws]))
        return torch.cat([pos, quat], dim=1).double().numpy()

    want = pytorch(torch.float64)
    floor = _errors(engine_poses(thermalloc_bin, weights, frames, "cpu"), want, cfg)
    torch_f32 = _errors(pytorch(torch.float32), want, cfg)
    engine_f32 = _errors(engine_poses(thermalloc_bin, weights, frames, "gpu"), want, cfg)
    print(f"{name} f32 (position/std, quaternion): engine {engine_f32[0]:.2e} {engine_f32[1]:.2e}, "
          f"PyTorch {torch_f32[0]:.2e} {torch_f32[1]:.2e}, f32 output {floor[0]:.2e} {floor[1]:.2e}")
    for what, e, t, f in zip(["position", "rotation"], engine_f32, torch_f32, floor):
        assert e <= FIDELITY_FACTOR * max(t, f), f"f32 {what}: engine {e:.2e}, PyTorch {t:.2e}, f32 output {f:.2e}"
    # f16 storage against PyTorch's .half(): the engine accumulates in f32, so it is closer.
    torch_f16 = _errors(pytorch(torch.float16), want, cfg)
    engine_f16 = _errors(engine_poses(thermalloc_bin, weights, frames, "gpu", ["--precision", "f16"]), want, cfg)
    print(f"{name} f16: engine {engine_f16[0]:.2e} {engine_f16[1]:.2e}, "
          f"PyTorch .half() {torch_f16[0]:.2e} {torch_f16[1]:.2e}")
    for what, e, t in zip(["position", "rotation"], engine_f16, torch_f16):
        assert e <= t, f"f16 {what}: engine {e:.2e}, PyTorch .half() {t:.2e}"
