"""`python -m thermalloc_train fit`: the paper's recipe (Adam, lr 5e-5, batch 8, dropout 0.1,
the learnable-weight L1 loss from β = −3, γ = 0, positions normalised by the training set),
with a checkpoint per epoch, resume, and the validation error table after each epoch; on a
CUDA GPU when there is one (the paper trained on an RTX 3090), optionally in mixed precision."""

from __future__ import annotations

import argparse
import json
import os
import time

import numpy as np
import torch
from torch.utils.data import DataLoader, TensorDataset

from .config import ThermalLocConfig
from .data import read_frame, read_sequence
from .loss import ThermalLocLoss
from .model import build, save
from .preprocess import preprocess


def load_split(folders, cfg):
    samples = [s for f in folders for s in read_sequence(f)]
    x = torch.stack([preprocess(read_frame(s.frame), cfg) for s in samples])
    pos = torch.tensor(np.stack([s.position for s in samples]), dtype=torch.float32)
    quat = torch.tensor(np.stack([s.quaternion for s in samples]), dtype=torch.float32)
    return x, pos, quat


def errors(model, x, pos, quat, batch=32):
    """§5 per frame: position error (m), rotation error (°), on the model's device."""
    model.eval()
    device = next(model.parameters()).device
    p_err, r_err = [], []
    with torch.no_grad():
        for i in range(0, len(x), batch):
            p, q = model.poses(x[i:i + batch].to(device))
            p_err.append((p.cpu() - pos[i:i + batch]).norm(dim=-1))
            dot = (q.cpu() * quat[i:i + batch]).sum(-1).abs().clamp(max=1.0)
            r_err.append(2 * torch.rad2deg(torch.acos(dot)))
    return torch.cat(p_err).numpy(), torch.cat(r_err).numpy()


def default_device() -> str:
    return "cuda" if torch.cuda.is_available() else "cpu"


def table(p_err, r_err) -> str:
    return (f"median {np.median(p_err):.3f} m {np.median(r_err):.3f}°, "
            f"mean {np.mean(p_err):.3f} m {np.mean(r_err):.3f}°")


def add_recipe(f, epochs: int):
    """The training options `fit` and `ablation` share."""
    f.add_argument("--train", nargs="+", required=True, help="training sequence folders")
    f.add_argument("--val", required=True, help="validation sequence folder")
    f.add_argument("--epochs", type=int, default=epochs)
    f.add_argument("--batch", type=int, default=8)
    f.add_argument("--lr", type=float, default=5e-5)
    f.add_argument("--dropout", type=float, default=0.1)
    f.add_argument("--beta", type=float, default=-3.0)
    f.add_argument("--gamma", type=float, default=0.0)
    f.add_argument("--config", default="{}", help="JSON overriding config fields (§2, §6)")
    f.add_argument("--pretrained", action="store_true", help="ImageNet backbone weights, if cached")
    f.add_argument("--half", action="store_true", help="store the weights as f16")
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's choice)")
    f.add_argument("--device", default=None,
                   help="where to train: cuda, cuda:1, cpu, … (default: cuda when available, else cpu)")
    f.add_argument("--amp", action="store_true",
                   help="mixed precision (autocast; a gradient scaler on CUDA)")
    f.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")


def main(argv=None):
    from . import ablation

    ap = argparse.ArgumentParser(prog="python -m thermalloc_train")
    sub = ap.add_subparsers(dest="command", required=True)
    f = sub.add_parser("fit", help="train on sequence folders and save a weights file for thermalloc")
    add_recipe(f, epochs=30)
    f.add_argument("--out", required=True, help="the .safetensors file to write")
    f.add_argument("--resume", action="store_true", help="continue from the last epoch checkpoint")
    ablation.add_parser(sub)
    a = ap.parse_args(argv)
    if a.command == "ablation":
        return ablation.run(a)
    fit(a)


def fit(a) -> dict:
    """Trains one model as the options say and saves it to `a.out`; returns the last
    validation errors (PyTorch's, per §5) and the training time."""
    torch.manual_seed(a.seed)
    if a.threads:
        torch.set_num_threads(a.threads)
    cfg = ThermalLocConfig(**json.loads(a.config))
    train_x, train_p, train_q = load_split(a.train, cfg)
    cfg.position_mean = train_p.mean(0).tolist()
    cfg.position_std = train_p.std(0).clamp(min=1e-6).tolist()
    val_x, val_p, val_q = load_split([a.val], cfg)
    print(f"train: {len(train_x)} frames from {len(a.train)} sequences; val: {len(val_x)} frames", flush=True)

    device = torch.device(getattr(a, "device", None) or default_device())
    amp = getattr(a, "amp", False)
    model = build(cfg, pretrained=a.pretrained, dropout=a.dropout).to(device)
    loss_fn = ThermalLocLoss(a.beta, a.gamma, cfg.rotation).to(device)
    opt = torch.optim.Adam(list(model.parameters()) + list(loss_fn.parameters()), lr=a.lr)
    # f16 autocast needs the scaler against underflowing gradients; bf16 on the CPU does not.
    scaler = torch.amp.GradScaler(device.type, enabled=amp and device.type == "cuda")
    amp_dtype = torch.float16 if device.type == "cuda" else torch.bfloat16
    checkpoint = a.out + ".checkpoint.pt"
    start, began = 0, time.time()
    if getattr(a, "resume", False) and os.path.exists(checkpoint):
        state = torch.load(checkpoint, weights_only=False, map_location=device)
        model.load_state_dict(state["model"])
        loss_fn.load_state_dict(state["loss"])
        opt.load_state_dict(state["optimizer"])
        start = state["epoch"] + 1
        print(f"resumed after epoch {start}", flush=True)
    mean = torch.tensor(cfg.position_mean, device=device)
    std = torch.tensor(cfg.position_std, device=device)
    loader = DataLoader(TensorDataset(train_x, train_p, train_q), batch_size=a.batch, shuffle=True,
                        num_workers=getattr(a, "workers", 0), pin_memory=device.type == "cuda")
    steps = len(loader)
    print(f"training on {device}{' with mixed precision' if amp else ''}", flush=True)
    for epoch in range(start, a.epochs):
        model.train()
        t0, total = time.time(), 0.0
        for step, (x, p, q) in enumerate(loader):
            x, p, q = (t.to(device, non_blocking=True) for t in (x, p, q))
            with torch.autocast(device.type, dtype=amp_dtype, enabled=amp):
                pos, rot = model(x)
            loss = loss_fn(pos.float(), rot.float(), (p - mean) / std, q)
            opt.zero_grad()
            scaler.scale(loss).backward()
            scaler.step(opt)
            scaler.update()
            total += loss.item()
            if (step + 1) % max(1, steps // 4) == 0:
                print(f"  epoch {epoch + 1} step {step + 1}/{steps} loss {total / (step + 1):.4f}", flush=True)
        p_err, r_err = errors(model, val_x, val_p, val_q)
        print(f"epoch {epoch + 1}/{a.epochs}: loss {total / steps:.4f}, {time.time() - t0:.0f} s; "
              f"val {table(p_err, r_err)}", flush=True)
        torch.save({"model": model.state_dict(), "loss": loss_fn.state_dict(), "optimizer": opt.state_dict(),
                    "epoch": epoch}, checkpoint)
    save(model, a.out, torch.float16 if a.half else torch.float32)
    print(f"wrote {a.out}", flush=True)
    p_err, r_err = errors(model, val_x, val_p, val_q)
    return {"pytorch_median_position": float(np.median(p_err)), "pytorch_median_rotation": float(np.median(r_err)),
            "train_seconds": time.time() - began, "parameters": sum(p.numel() for p in model.parameters())}
