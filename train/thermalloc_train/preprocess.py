"""Preprocessing (§4), the same steps as the engine's, for training and for checking it."""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F

from .config import ThermalLocConfig


def gaussian_taps(sigma: float) -> np.ndarray:
    r = math.ceil(3 * sigma)
    i = np.arange(-r, r + 1, dtype=np.float64)
    w = np.exp(-(i * i) / (2 * sigma * sigma))
    return w / w.sum()


def reflect101(index: np.ndarray, n: int) -> np.ndarray:
    """OpenCV's BORDER_REFLECT_101 (−1 reads 1, n reads n−2), repeated for wide kernels."""
    if n == 1:
        return np.zeros_like(index)
    i = index.copy()
    while ((i < 0) | (i >= n)).any():
        i = np.where(i < 0, -i, i)
        i = np.where(i >= n, 2 * n - 2 - i, i)
    return i


def sharpened(raw: np.ndarray, cfg: ThermalLocConfig, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Steps 1–3 in `dtype`: the 8-bit scale, contrast/brightness, unsharp sharpening."""
    p = torch.from_numpy(raw.astype(np.float64)).to(dtype)  # 8- and 16-bit values are exact in f32
    if raw.dtype == np.uint16:
        if cfg.raw_range == "minmax":
            lo, hi = p.min(), p.max()
        else:
            lo, hi = (torch.tensor(float(v), dtype=dtype) for v in cfg.raw_range)
        p = torch.zeros_like(p) if hi == lo else torch.clamp(255.0 * (p - lo) / (hi - lo), 0, 255)
    p = torch.clamp(cfg.contrast * p + cfg.brightness, 0, 255)
    if cfg.sharpen == 0:
        return p
    taps = torch.from_numpy(gaussian_taps(cfg.sigma)).to(dtype)
    r = len(taps) // 2
    h, w = p.shape
    columns = [torch.from_numpy(reflect101(np.arange(w) + k - r, w)) for k in range(len(taps))]
    rows = [torch.from_numpy(reflect101(np.arange(h) + k - r, h)) for k in range(len(taps))]
    blurred_rows = sum(t * p[:, i] for t, i in zip(taps, columns))
    g = sum(t * blurred_rows[i, :] for t, i in zip(taps, rows))
    return torch.clamp(p + cfg.sharpen * (p - g), 0, 255)


def preprocess(raw: np.ndarray, cfg: ThermalLocConfig, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """All of §4 in `dtype`: the network input [3, input_height, input_width] of one frame."""
    t = sharpened(raw, cfg, dtype)[None, None]
    if tuple(t.shape[-2:]) != (cfg.input_height, cfg.input_width):
        t = F.interpolate(t, size=(cfg.input_height, cfg.input_width), mode="bilinear", align_corners=False, antialias=False)
    x = t[0, 0] / 255.0
    mean = torch.tensor(cfg.pixel_mean, dtype=dtype)[:, None, None]
    std = torch.tensor(cfg.pixel_std, dtype=dtype)[:, None, None]
    return (x[None] - mean) / std
