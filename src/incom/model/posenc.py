"""Shared 3D positional encoding: voxels and patches live in one base frame, so they share one encoder."""

from __future__ import annotations

import math

import torch
from torch import nn


class PositionEncoder(nn.Module):
    """xyz (metres) -> Fourier features (periods 0.05..8 m) -> MLP -> dim."""

    def __init__(self, dim: int, num_freqs: int = 8, max_period: float = 8.0, min_period: float = 0.05):
        super().__init__()
        periods = torch.logspace(math.log10(min_period), math.log10(max_period), num_freqs)
        self.register_buffer("freqs", 2 * math.pi / periods, persistent=False)
        self.mlp = nn.Sequential(nn.Linear(3 + 6 * num_freqs, dim), nn.GELU(), nn.Linear(dim, dim))

    def forward(self, xyz: torch.Tensor) -> torch.Tensor:
        ang = xyz.unsqueeze(-1) * self.freqs  # (..., 3, F)
        feats = torch.cat([xyz, ang.sin().flatten(-2), ang.cos().flatten(-2)], dim=-1)
        return self.mlp(feats)
