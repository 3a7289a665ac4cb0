"""A randomly initialised model of every system (§3, §6) saved by `save` gives the same poses in
PyTorch (eval, float64) and in `thermalloc infer` on the GPU and the CPU backends."""

import csv
import io
import os
import subprocess

import numpy as np
import pytest
import torch
from safetensors.torch import load_file, save_file

from conftest import random_frame, write_png
from thermalloc_train import ThermalLocConfig, build, load, save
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


def engine_poses(binary, weights, frames, backend, args=(), env=None):
    out = subprocess.run([binary, "infer", "--weights", weights, "--backend", backend, *args, *frames],
                         check=True, capture_output=True, text=True, env=env).stdout
    rows = list(csv.reader(io.StringIO(out)))
    assert rows[0] == ["frame", "x", "y", "z", "qw", "qx", "qy", "qz"]
    return np.array([[float(v) for v in r[1:]] for r in rows[1:]])


# Every system (§3, §6) with the frames it is run on: (height, width, 16-bit), other sizes than
# the input among them, so the resize runs.
SYSTEMS = {
    "tiny": (TINY, [(64, 96, False), (80, 120, True), (53, 77, True)]),
    # Issue 19's case: the contract's transformer at 64×96 with contrast, brightness and sharpening.
    "sharpened": ({"input_height": 64, "input_width": 96, "contrast": 1.2, "brightness": -10.0, "sharpen": 1.0,
                   "sigma": 1.0}, [(64, 96, False), (80, 120, True), (53, 77, True), (100, 150, True)]),
    # Table III's depths: every depth >= 1 runs.
    "depth1": ({**TINY, "depth": 1}, [(64, 96, False), (53, 77, True)]),
    "depth3": ({**TINY, "depth": 3}, [(64, 96, True), (80, 120, False)]),
    "default": ({}, [(270, 480, True), (300, 500, False)]),
    # §6's systems: Tables II, IV and V.
    "resnet18": ({**TINY, "backbone": "resnet18"}, [(64, 96, True), (53, 77, False)]),
    "resnet34": ({**TINY, "backbone": "resnet34"}, [(64, 96, True), (80, 120, False)]),
    "patch_first": ({**TINY, "bridge": "patch_first", "patch_size": [2, 3], "input_height": 128, "input_width": 192},
                    [(128, 192, True), (100, 150, False)]),
    "patch_first_resnet": ({**TINY, "bridge": "patch_first", "backbone": "resnet18", "patch_size": [1, 3]},
                           [(64, 96, True), (70, 90, False)]),
    "pooled": ({**TINY, "bridge": "pooled"}, [(64, 96, True), (53, 77, False)]),
    "none": ({**TINY, "bridge": "none"}, [(64, 96, True), (53, 77, False)]),
    "posenet": ({**TINY, "architecture": "posenet", "feat_dim": 64}, [(64, 96, True), (53, 77, False)]),
    "atloc": ({**TINY, "architecture": "atloc", "backbone": "resnet18", "feat_dim": 64},
              [(64, 96, True), (80, 120, False)]),
}

# Frames added to each system's own, of random sizes around the input's, so that the fidelity
# figures below are root-mean-squares over enough outputs to be stable.
EXTRA_FRAMES = {"default": 3}


class Run:
    """One system's model saved by `save`, its frames, and its poses from PyTorch (float64, f32,
    .half()) and from the engine (CPU reference, GPU f32, GPU f16), tuning off so that the GPU runs
    the adapter's fixed picks."""

    def __init__(self, binary, folder, name):
        fields, sizes = SYSTEMS[name]
        torch.manual_seed(1)
        self.cfg = cfg = ThermalLocConfig(**fields)
        model = build(cfg)
        randomise(model, torch.Generator().manual_seed(2))
        model.eval()
        self.model = model
        self.weights = weights = str(folder / f"{name}.safetensors")
        save(model, weights)
        rng = np.random.default_rng(3)
        extra = [(int(cfg.input_height * rng.uniform(0.7, 1.5)), int(cfg.input_width * rng.uniform(0.7, 1.5)), i % 2 == 0)
                 for i in range(EXTRA_FRAMES.get(name, 4))]
        self.frames = [write_png(str(folder / f"{name}{i}.png"), random_frame(rng, h, w, s))
                       for i, (h, w, s) in enumerate(sizes + extra)]
        raws = [read_frame(f) for f in self.frames]

        def pytorch(dtype, preprocessing=None):
            """The network in `dtype` on frames preprocessed in `preprocessing` (the same unless
            given), then cast."""
            m = load(weights).to(dtype).eval()
            with torch.no_grad():
                frames = [preprocess(r, cfg, preprocessing or dtype).to(dtype) for r in raws]
                pos, quat = m.poses(torch.stack(frames))
            return torch.cat([pos, quat], dim=1).double().numpy()

        self.want = pytorch(torch.float64)
        self.pytorch_f32 = pytorch(torch.float32)
        self.pytorch_f16 = pytorch(torch.float16)
        # The f16 network on frames preprocessed in f32, as the engine preprocesses them: its
        # input is not quantised to f16 before the network's first layer rounds it.
        self.pytorch_f16_net = pytorch(torch.float16, torch.float32)
        env = {**os.environ, "THERMALLOC_TUNE": "off"}
        self.engine = {backend: engine_poses(binary, weights, self.frames, backend, env=env) for backend in ["cpu", "gpu"]}
        self.engine_f16 = engine_poses(binary, weights, self.frames, "gpu", ["--precision", "f16"], env=env)

    def errors(self, got):
        """Root-mean-square position error over position_std, and quaternion component error."""
        position = (got[:, :3] - self.want[:, :3]) / np.array(self.cfg.position_std)
        rotation = got[:, 3:] - self.want[:, 3:]
        assert np.isfinite(got).all() and got.shape == self.want.shape, got
        return np.sqrt(np.mean(position ** 2)), np.sqrt(np.mean(rotation ** 2))


@pytest.fixture(scope="module")
def runs(thermalloc_bin, tmp_path_factory):
    """Each system run once for the module, when a test first asks for it."""
    done = {}

    def run(name):
        if name not in done:
            done[name] = Run(thermalloc_bin, tmp_path_factory.mktemp(name), name)
        return done[name]

    return run


@pytest.mark.parametrize("name", list(SYSTEMS))
def test_pytorch_and_engine_agree(runs, thermalloc_bin, name):
    run = runs(name)
    # `info` counts the parameters as PyTorch does (BN statistics are buffers).
    info = subprocess.run([thermalloc_bin, "info", "--weights", run.weights], check=True, capture_output=True,
                          text=True).stdout
    total = int(info.split("parameters:")[1].split("total ")[1].split()[0])
    assert total == sum(p.numel() for p in run.model.parameters()), info
    want = run.want
    # The frames give different poses: the check is not between constants.
    assert np.ptp(want[:, 0]) > 1e-3, want
    for backend, got in run.engine.items():
        assert got.shape == want.shape, (backend, got.shape)
        scale = np.maximum(1.0, np.abs(want[:, :3]))
        assert np.max(np.abs(got[:, :3] - want[:, :3]) / scale) < 5e-5, (backend, got, want)
        assert np.max(np.abs(got[:, 3:] - want[:, 3:])) < 5e-5, (backend, got, want)


# How far the engine's f32 error against float64 may exceed PyTorch f32's on one system. Both
# round every stored activation to f32 (at the default config the backbone's features come out
# 1.2e-6 and 1.3e-6 off), so on one model which of the two is ahead is chance: over other weight
# seeds and frames the ratio ranged from 0.25 to 1.7. Over all the systems together the engine
# must be ahead.
NOISE_BAND = 2.0


def test_engine_f32_is_as_close_to_float64_as_pytorch_f32_and_f16_closer_than_half(runs):
    ratios, ratios_f16 = [], []
    for name in SYSTEMS:
        run = runs(name)
        # The f64 reference printed as f32: no f32 output can be closer than about this.
        floor = run.errors(run.engine["cpu"])
        engine, torch_f32 = run.errors(run.engine["gpu"]), run.errors(run.pytorch_f32)
        engine_f16, torch_f16 = run.errors(run.engine_f16), run.errors(run.pytorch_f16)
        torch_f16_net = run.errors(run.pytorch_f16_net)
        print(f"{name}: f32 engine {engine[0]:.2e} / {engine[1]:.2e}, PyTorch {torch_f32[0]:.2e} / {torch_f32[1]:.2e}, "
              f"output {floor[0]:.2e} / {floor[1]:.2e}; f16 engine {engine_f16[0]:.2e} / {engine_f16[1]:.2e}, "
              f"PyTorch .half() {torch_f16[0]:.2e} / {torch_f16[1]:.2e}, "
              f"on f32 preprocessing {torch_f16_net[0]:.2e} / {torch_f16_net[1]:.2e}")
        for i, what in enumerate(["position", "rotation"]):
            ratio = engine[i] / max(torch_f32[i], floor[i])
            ratios.append(ratio)
            assert ratio <= NOISE_BAND, f"{name} f32 {what}: engine {engine[i]:.2e}, PyTorch {torch_f32[i]:.2e}"
            # f16 storage, f32 arithmetic: closer than PyTorch's .half(), which computes in f16.
            assert engine_f16[i] <= torch_f16[i], f"{name} f16 {what}: engine {engine_f16[i]:.2e}, " \
                                                  f"PyTorch .half() {torch_f16[i]:.2e}"
            # Against PyTorch's f16 network given the same f32-preprocessed input the two store
            # the same f16 activations, so which is ahead on one system is chance, as for f32.
            ratio = engine_f16[i] / torch_f16_net[i]
            ratios_f16.append(ratio)
            assert ratio <= NOISE_BAND, f"{name} f16 {what}: engine {engine_f16[i]:.2e}, " \
                                        f"PyTorch f16 on f32 preprocessing {torch_f16_net[i]:.2e}"
    mean = float(np.exp(np.mean(np.log(ratios))))
    mean_f16 = float(np.exp(np.mean(np.log(ratios_f16))))
    print(f"engine f32 error over PyTorch f32's, geometric mean over {len(ratios)}: {mean:.2f}; "
          f"f16 over PyTorch f16 on f32 preprocessing: {mean_f16:.2f}")
    assert mean <= 1.0, f"the engine's f32 error is {mean:.2f}× PyTorch f32's over every system"
    assert mean_f16 <= 1.0, f"the engine's f16 error is {mean_f16:.2f}× PyTorch f16's over every system"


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
