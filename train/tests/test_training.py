"""The loss against hand-computed values, and a few training steps that lower it."""

import math

import pytest
import torch

from thermalloc_train import ThermalLoc, ThermalLocConfig, ThermalLocLoss, log_quaternion


def test_loss_by_hand():
    # Position off by (3, 0, 0): mean |Δ| = 1. Rotation 0.2 rad about x: log q = (0.1, 0, 0),
    # mean |Δ| = 0.1/3. β = −3, γ = 0.
    loss = ThermalLocLoss(-3.0, 0.0)
    half = 0.1
    q = torch.tensor([[math.cos(half), math.sin(half), 0.0, 0.0]])
    value = loss(torch.tensor([[3.0, 0, 0]]), q, torch.zeros(1, 3), torch.tensor([[1.0, 0, 0, 0]]))
    assert abs(value.item() - (math.exp(3.0) - 3.0 + 0.1 / 3.0)) < 1e-5
    # q and −q have the same log; identity's is zero.
    assert torch.allclose(log_quaternion(q), log_quaternion(-q))
    assert torch.equal(log_quaternion(torch.tensor([[1.0, 0, 0, 0]])), torch.zeros(1, 3))
    same = loss(torch.zeros(1, 3), q, torch.zeros(1, 3), q)
    assert abs(same.item() - (-3.0)) < 1e-6


def test_a_few_steps_lower_the_loss():
    torch.manual_seed(0)
    cfg = ThermalLocConfig(input_height=64, input_width=96, dim=32, depth=1, heads=2, dim_head=16, mlp_dim=64,
                           head_hidden=16)
    model = ThermalLoc(cfg, dropout=0.0)
    loss_fn = ThermalLocLoss()
    opt = torch.optim.Adam(list(model.parameters()) + list(loss_fn.parameters()), lr=1e-3)
    x = torch.randn(4, 3, 64, 96)
    pos = torch.randn(4, 3)
    quat = torch.nn.functional.normalize(torch.randn(4, 4), dim=-1)
    losses = []
    for _ in range(12):
        p, r = model(x)
        loss = loss_fn(p, r, pos, quat)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(loss.item())
    assert losses[-1] < losses[0] - 1.0, losses


def test_fit_writes_checkpoints_and_resumes(tmp_path):
    import json
    import os

    import numpy as np
    from PIL import Image

    from thermalloc_train import load
    from thermalloc_train.fit import main

    rng = np.random.default_rng(0)
    for name in ["a", "b"]:
        d = tmp_path / name
        (d / "f").mkdir(parents=True)
        rows = ["frame,x,y,z,qw,qx,qy,qz"]
        for i in range(4):
            Image.fromarray((rng.uniform(0, 1, (32, 48)) * 60000).astype(np.uint16)).save(d / "f" / f"{i}.png")
            rows.append(f"f/{i}.png,{i},{2 * i},0.5,1,0,0,0")
        (d / "poses.csv").write_text("\n".join(rows) + "\n")
    out = str(tmp_path / "m.safetensors")
    config = json.dumps(dict(input_height=32, input_width=48, dim=16, depth=1, heads=2, dim_head=8, mlp_dim=16,
                             head_hidden=8))
    common = ["fit", "--train", str(tmp_path / "a"), "--val", str(tmp_path / "b"), "--out", out,
              "--batch", "4", "--config", config]
    main(common + ["--epochs", "1"])
    assert os.path.exists(out + ".checkpoint.pt")
    # Resumed in mixed precision on an explicit device (bf16 autocast on the CPU).
    main(common + ["--epochs", "2", "--resume", "--device", "cpu", "--amp"])
    model = load(out)
    # Positions are normalised by the training set: mean of x over 0..3 is 1.5.
    assert abs(model.cfg.position_mean[0] - 1.5) < 1e-6
    assert model.cfg.input_width == 48


def test_the_ablation_runs_end_to_end_on_the_synthetic_scene(tmp_path, thermalloc_bin, monkeypatch):
    import json
    import subprocess

    from thermalloc_train.ablation import SYSTEMS
    from thermalloc_train.fit import main

    monkeypatch.setenv("THERMALLOC_TUNE", "off")  # the fixed policy: tuning would only cost time here
    passes = []
    for p in range(3):
        d = str(tmp_path / f"pass{p}")
        subprocess.run([thermalloc_bin, "synth", "--out", d, "--frames", "8", "--pass", str(p), "--seed", "7",
                        "--width", "48", "--height", "32"], check=True, capture_output=True)
        passes.append(d)
    out = tmp_path / "ablation"
    shared = dict(input_height=32, input_width=48, dim=16, depth=1, heads=2, dim_head=8, mlp_dim=16, head_hidden=8,
                  feat_dim=16, patch_size=[1, 2])
    # AtLoc, ThermalLoc, EfficientNet-only, Patch-First: a baseline, a transformer and a bridge.
    rows = [i + 1 for i, s in enumerate(SYSTEMS) if s[1].split(" ")[0] in ("AtLoc", "ThermalLoc", "Patch-First")][:3]
    rows.append(next(i + 1 for i, s in enumerate(SYSTEMS) if s[2] == {"bridge": "none"}))
    main(["ablation", "--train", passes[0], passes[1], "--val", passes[2], "--out", str(out), "--epochs", "1",
          "--batch", "4", "--config", json.dumps(shared), "--systems", ",".join(map(str, rows)),
          "--thermalloc", thermalloc_bin, "--bench-batch", "2"])
    table = json.loads((out / "ablation.json").read_text())
    assert [r["system"] for r in table] == [SYSTEMS[i - 1][1] for i in rows]
    for r in table:
        assert r["frames"] == 8 and r["frames_per_second"] > 0 and r["gflop_per_frame"] > 0, r
        assert r["median_rotation_deg"] > 0 and r["mean_position_m"] > 0, r
    md = (out / "ablation.md").read_text()
    assert md.startswith("| table | system |") and all(s in md for s in (r["system"] for r in table))


def _small_systems():
    from thermalloc_train.ablation import SYSTEMS

    shared = dict(input_height=32, input_width=48, dim=16, depth=1, heads=2, dim_head=8, mlp_dim=16, head_hidden=8,
                  feat_dim=16, patch_size=[1, 2])
    return [(name, {**shared, **fields}) for _, name, fields in SYSTEMS]


def test_every_system_runs_on_the_meta_device():
    # Constants made on the CPU would meet the meta device's activations and raise a device
    # mismatch: every tensor of forward and poses must follow the input's device.
    from thermalloc_train import build

    systems = _small_systems()
    assert len(systems) > 5
    for name, fields in systems:
        model = build(ThermalLocConfig(**fields), dropout=0.0).to("meta").eval()
        x = torch.empty(2, 3, 32, 48, device="meta")
        pos, rot = model.poses(x)
        assert pos.device.type == "meta" and tuple(pos.shape) == (2, 3), name
        assert rot.device.type == "meta" and tuple(rot.shape) == (2, 4), name


def test_load_takes_every_file_the_engine_takes(tmp_path, thermalloc_bin):
    import subprocess

    from safetensors.torch import save_file

    from thermalloc_train import build, load
    from thermalloc_train.model import CONFIG_KEY

    cfg = ThermalLocConfig(input_height=64, input_width=96, dim=16, depth=1, heads=2, dim_head=8, mlp_dim=16,
                           head_hidden=8)
    model = build(cfg).eval()
    # A torchvision classifier the engine ignores, and no num_batches_tracked.
    state = {k: v for k, v in model.state_dict().items() if not k.endswith("num_batches_tracked")}
    state["backbone.classifier.1.weight"] = torch.randn(1000, 1280)
    path = str(tmp_path / "extra.safetensors")
    save_file(state, path, metadata={CONFIG_KEY: cfg.to_json()})
    info = subprocess.run([thermalloc_bin, "info", "--verbose", "--weights", path], capture_output=True, text=True)
    assert info.returncode == 0 and "backbone.classifier.1.weight" in info.stdout, info.stderr
    loaded = load(path)
    assert loaded.unused_keys == ["backbone.classifier.1.weight"]
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v) or k.endswith("num_batches_tracked"), k
    # A tensor the model needs is as missing for load as for the engine.
    del state["fc_position.2.bias"]
    save_file(state, path, metadata={CONFIG_KEY: cfg.to_json()})
    info = subprocess.run([thermalloc_bin, "info", "--weights", path], capture_output=True, text=True)
    assert info.returncode != 0 and "fc_position.2.bias" in info.stderr
    with pytest.raises(KeyError, match="fc_position.2.bias"):
        load(path)
