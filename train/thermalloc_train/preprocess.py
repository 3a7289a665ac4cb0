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


def sharpened(raw: np.ndarray, cfg: ThermalLocConfig) -> np.ndarray:
    """Steps 1–3 in float64: the 8-bit scale, contrast/brightness, unsharp sharpening."""
    p = raw.astype(np.float64)
    if raw.dtype == np.uint16:
        if cfg.raw_range == "minmax":
            lo, hi = p.min(), p.max()
        else:
            lo, hi = float(cfg.raw_range[0]), float(cfg.raw_range[1])
        p = np.zeros_like(p) if hi == lo else np.clip(255.0 * (p - lo) / (hi - lo), 0, 255)
    p = np.clip(cfg.contrast * p + cfg.brightness, 0, 255)
    if cfg.sharpen == 0:
        return p
    taps = gaussian_taps(cfg.sigma)
    r = len(taps) // 2
    h, w = p.shape
    rows = sum(t * p[:, reflect101(np.arange(w) + k - r, w)] for k, t in enumerate(taps))
    g = sum(t * rows[reflect101(np.arange(h) + k - r, h), :] for k, t in enumerate(taps))
    return np.clip(p + cfg.sharpen * (p - g), 0, 255)


def preprocess(raw: np.ndarray, cfg: ThermalLocConfig, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """All of §4: the network input [3, input_height, input_width] of one frame."""
    t = torch.from_numpy(sharpened(raw, cfg)).to(dtype)[None, None]
    if tuple(t.shape[-2:]) != (cfg.input_height, cfg.input_width):
        t = F.interpolate(t, size=(cfg.input_height, cfg.input_width), mode="bilinear", align_corners=False, antialias=False)
    x = t[0, 0] / 255.0
    mean = torch.tensor(cfg.pixel_mean, dtype=dtype)[:, None, None]
    std = torch.tensor(cfg.pixel_std, dtype=dtype)[:, None, None]
    return (x[None] - mean) / std
