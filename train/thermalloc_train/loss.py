"""The paper's loss (§5): L1 on position and on the log quaternion, weighted by learnable
β and γ: L = mean|l − l̂|·e^−β + β + mean|log q − log q̂|·e^−γ + γ."""

from __future__ import annotations

import torch
from torch import nn


def log_quaternion(q: torch.Tensor) -> torch.Tensor:
    """log q = acos(w)·v/‖v‖ of the unit quaternion on the w >= 0 hemisphere (0 when v = 0),
    computed as atan2(‖v‖, w)·v/‖v‖, which has a gradient at w = 1."""
    q = q / q.norm(dim=-1, keepdim=True)
    q = torch.where(q[..., :1] < 0, -q, q)
    w, v = q[..., :1], q[..., 1:]
    norm = v.norm(dim=-1, keepdim=True)
    safe = torch.where(norm == 0, torch.ones_like(norm), norm)
    return torch.where(norm == 0, torch.zeros_like(v), torch.atan2(norm, w) * v / safe)


class ThermalLocLoss(nn.Module):
    def __init__(self, beta: float = -3.0, gamma: float = 0.0, rotation: str = "quaternion"):
        super().__init__()
        self.beta = nn.Parameter(torch.tensor(float(beta)))
        self.gamma = nn.Parameter(torch.tensor(float(gamma)))
        self.rotation = rotation

    def forward(self, position, rotation, true_position, true_quaternion):
        """position: the head output (normalised, like true_position); rotation: the raw
        rotation output (4 numbers, or the log quaternion itself)."""
        predicted_log = rotation if self.rotation == "log_quaternion" else log_quaternion(rotation)
        l_pos = (position - true_position).abs().mean()
        l_rot = (predicted_log - log_quaternion(true_quaternion)).abs().mean()
        return l_pos * torch.exp(-self.beta) + self.beta + l_rot * torch.exp(-self.gamma) + self.gamma
