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


# Weight seeds (build, randomise) each system's fidelity is measured over: on one set of weights
# which of the engine and PyTorch is ahead is partly which roundings land where, so the engine
# must be ahead on each system over several. The first is the one every test runs (and the only
# one the CPU reference runs on: in f64 at 270×480 it takes a minute).
WEIGHT_SEEDS = [(1, 2), (2, 1002), (3, 1003), (4, 1004)]


class Run:
    """One system's model saved by `save` (weights from `seed`), its frames, and its poses from
    PyTorch (eval, float64, f32, .half()) and from the engine (GPU f32, GPU f16, and with `cpu` the
    CPU reference), tuning off so that the GPU runs the adapter's fixed picks."""

    def __init__(self, binary, folder, name, seed=WEIGHT_SEEDS[0], cpu=True):
        fields, sizes = SYSTEMS[name]
        torch.manual_seed(seed[0])
        self.cfg = cfg = ThermalLocConfig(**fields)
        model = build(cfg)
        randomise(model, torch.Generator().manual_seed(seed[1]))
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
        backends = ["cpu", "gpu"] if cpu else ["gpu"]
        self.engine = {backend: engine_poses(binary, weights, self.frames, backend, env=env) for backend in backends}
        self.engine_f16 = engine_poses(binary, weights, self.frames, "gpu", ["--precision", "f16"], env=env)

    def errors(self, got):
        return pose_errors(got, self.want, self.cfg.position_std)


def pose_errors(got, want, position_std):
    """Root-mean-square position error over position_std, and quaternion component error, q and
    -q being one rotation: where w is near 0 the w >= 0 hemisphere puts a rounding's worth either
    side of it at opposite signs."""
    assert got.shape == want.shape and np.isfinite(got).all(), got
    position = (got[:, :3] - want[:, :3]) / np.array(position_std)
    q, q_want = got[:, 3:], want[:, 3:]
    nearer = np.linalg.norm(q - q_want, axis=1) <= np.linalg.norm(q + q_want, axis=1)
    rotation = np.where(nearer[:, None], q - q_want, q + q_want)
    return np.sqrt(np.mean(position ** 2)), np.sqrt(np.mean(rotation ** 2))


def test_pose_errors_take_the_nearer_of_q_and_minus_q():
    # Two frames at w ~ 0: the second came out on the other side of the hemisphere's edge.
    want = np.array([[1.0, 2.0, 3.0, 1e-4, 0.6, -0.8, 0.0], [0.0, 0.0, 0.0, 0.5, 0.5, 0.5, 0.5]])
    got = want.copy()
    got[0, 0] += 0.5
    got[1, 3:] *= -1.0
    got[1, 4] -= 3e-3
    position, rotation = pose_errors(got, want, [5.0, 1.0, 1.0])
    assert np.isclose(position, np.sqrt(0.1 ** 2 / 6))
    assert np.isclose(rotation, np.sqrt(3e-3 ** 2 / 8))
    # Component by component without the sign, the second frame is about 1 off.
    assert np.sqrt(np.mean((got[:, 3:] - want[:, 3:]) ** 2)) > 0.7


@pytest.fixture(scope="module")
def runs(thermalloc_bin, tmp_path_factory):
    """Each system (and weight seed) run once for the module, when a test first asks for it; the
    CPU reference on the first seed only."""
    done = {}

    def run(name, seed=WEIGHT_SEEDS[0]):
        if (name, seed) not in done:
            folder = tmp_path_factory.mktemp(f"{name}-{seed[0]}")
            done[name, seed] = Run(thermalloc_bin, folder, name, seed, cpu=seed == WEIGHT_SEEDS[0])
        return done[name, seed]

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


# How far the engine's error against float64 may exceed PyTorch's on one set of weights. Both
# round every stored activation (at the default config the backbone's features come out 1.2e-6
# and 1.3e-6 off in f32), so on one model which of the two is ahead is partly chance: over
# WEIGHT_SEEDS the ratio ranged from 0.33 to 1.92 in f32 and from 0.14 to 1.46 in f16 on
# 2026-12-25. Over the seeds of each system the engine must be ahead.
NOISE_BAND = 2.0


def geometric_mean(xs):
    return float(np.exp(np.mean(np.log(xs))))


def test_on_each_system_the_engine_is_closer_to_float64_than_pytorch_in_f32_and_f16(runs):
    every, every_f16 = [], []
    for name in SYSTEMS:
        ratios, ratios_f16 = [], []
        for seed in WEIGHT_SEEDS:
            run = runs(name, seed)
            # The f64 reference rounded to f32: no f32 output can be closer than about this.
            floor = run.errors(run.want.astype(np.float32).astype(np.float64))
            engine, torch_f32 = run.errors(run.engine["gpu"]), run.errors(run.pytorch_f32)
            engine_f16, torch_f16 = run.errors(run.engine_f16), run.errors(run.pytorch_f16)
            torch_f16_net = run.errors(run.pytorch_f16_net)
            print(f"{name} seed {seed}: f32 engine {engine[0]:.2e} / {engine[1]:.2e}, "
                  f"PyTorch {torch_f32[0]:.2e} / {torch_f32[1]:.2e}, output {floor[0]:.2e} / {floor[1]:.2e}; "
                  f"f16 engine {engine_f16[0]:.2e} / {engine_f16[1]:.2e}, "
                  f"PyTorch .half() {torch_f16[0]:.2e} / {torch_f16[1]:.2e}, "
                  f"on f32 preprocessing {torch_f16_net[0]:.2e} / {torch_f16_net[1]:.2e}")
            for i, what in enumerate(["position", "rotation"]):
                ratio = engine[i] / max(torch_f32[i], floor[i])
                ratios.append(ratio)
                assert ratio <= NOISE_BAND, f"{name} {seed} f32 {what}: engine {engine[i]:.2e}, " \
                                            f"PyTorch {torch_f32[i]:.2e}"
                # f16 storage, f32 arithmetic: closer than PyTorch's .half(), which computes in f16.
                assert engine_f16[i] <= torch_f16[i], f"{name} {seed} f16 {what}: engine {engine_f16[i]:.2e}, " \
                                                      f"PyTorch .half() {torch_f16[i]:.2e}"
                # Against PyTorch's f16 network given the same f32-preprocessed input the two
                # store the same f16 activations: which is ahead on one model is partly chance.
                ratio = engine_f16[i] / torch_f16_net[i]
                ratios_f16.append(ratio)
                assert ratio <= NOISE_BAND, f"{name} {seed} f16 {what}: engine {engine_f16[i]:.2e}, " \
                                            f"PyTorch f16 on f32 preprocessing {torch_f16_net[i]:.2e}"
        mean, mean_f16 = geometric_mean(ratios), geometric_mean(ratios_f16)
        print(f"{name}: engine f32 error over PyTorch f32's {mean:.2f}, f16 over PyTorch f16's {mean_f16:.2f} "
              f"(geometric means over {len(ratios) // 2} weight seeds)")
        assert mean <= 1.0, f"{name}: the engine's f32 error is {mean:.2f}× PyTorch f32's over its seeds"
        assert mean_f16 <= 1.0, f"{name}: the engine's f16 error is {mean_f16:.2f}× PyTorch f16's over its seeds"
        every += ratios
        every_f16 += ratios_f16
    print(f"over every system: f32 {geometric_mean(every):.2f} of {len(every)} figures, "
          f"f16 {geometric_mean(every_f16):.2f}")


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
